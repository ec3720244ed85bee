"""``lvmcal submit`` explains itself: an unreachable service or an unreadable file is one
line and exit code 2 (not a traceback), an HTTP error one line and exit 1; --help documents
--url and --timeout; the URL and key come from --url, the environment or the config file.
``lvmcal keys`` makes, lists and revokes API keys; ``serve`` / ``api`` refuse to bind a
public address in open mode unless told to."""

from __future__ import annotations

import json
import socket

import pytest

from service.cli import build_parser, main


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed again when the socket is


def test_unreachable_service_is_one_line_and_exit_2(tmp_path, capsys):
    f = tmp_path / "s.json"
    f.write_text("{}")
    url = f"http://127.0.0.1:{_closed_port()}"
    assert main(["submit", str(f), "--url", url, "--timeout", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and url in err[0] and "--url" in err[0], err


def test_unreadable_file_is_exit_2(tmp_path, capsys):
    assert main(["submit", str(tmp_path / "missing.json")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_help_documents_url_and_timeout():
    sub = build_parser()._subparsers._group_actions[0].choices["submit"]
    text = sub.format_help()
    assert "base URL of the service" in text and "seconds to wait" in text


# -- the service's URL and key: --url, environment, config file ---------------------------

def test_url_and_key_come_from_flag_environment_or_config(tmp_path):
    from service.cli import DEFAULT_URL, client_settings

    cfg = tmp_path / "config.toml"
    cfg.write_text('url = "http://cfg:1"\nkey = "from-config"\n')
    env = {"LVMCAL_CONFIG": str(cfg)}
    assert client_settings(None, env) == ("http://cfg:1", "from-config")
    env |= {"LVMCAL_URL": "http://env:2", "LVMCAL_TOKEN": "token"}
    assert client_settings(None, env) == ("http://env:2", "token")
    env["LVMCAL_API_KEY"] = "api-key"
    assert client_settings("http://flag:3", env) == ("http://flag:3", "api-key")
    # the default file under XDG_CONFIG_HOME, and nothing at all
    (tmp_path / "lvmcal").mkdir()
    (tmp_path / "lvmcal" / "config.toml").write_text('url = "http://xdg:4"\n')
    assert client_settings(None, {"XDG_CONFIG_HOME": str(tmp_path)}) == ("http://xdg:4", None)
    assert client_settings(None, {"XDG_CONFIG_HOME": str(tmp_path / "none")}) == (
        DEFAULT_URL, None)


@pytest.mark.parametrize("text", ['url = "http://x', 'URL = "http://x"', "url = 8000"])
def test_a_bad_config_file_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys, text):
    cfg = tmp_path / "config.toml"
    cfg.write_text(text)
    monkeypatch.setenv("LVMCAL_CONFIG", str(cfg))
    f = tmp_path / "s.json"
    f.write_text("{}")
    assert main(["submit", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(cfg) in err[0], err


def test_the_config_file_url_is_used(tmp_path, monkeypatch, capsys):
    url = f"http://127.0.0.1:{_closed_port()}"
    cfg = tmp_path / "config.toml"
    cfg.write_text(f'url = "{url}"\n')
    monkeypatch.setenv("LVMCAL_CONFIG", str(cfg))
    monkeypatch.delenv("LVMCAL_URL", raising=False)
    f = tmp_path / "s.json"
    f.write_text("{}")
    assert main(["submit", str(f), "--timeout", "1"]) == 2
    assert url in capsys.readouterr().err


# -- HTTP errors through the client: one line, exit 1 ------------------------------------

def test_a_refused_upload_is_one_line_and_exit_1(client):
    import io

    from service.cli import submit

    err = io.StringIO()
    assert submit(client, b'{"network_id": "nowhere"}', out=io.StringIO(), err=err) == 1
    lines = err.getvalue().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lvmcal submit: upload refused: HTTP 422")
    assert "kind" in lines[0]


def test_a_closed_service_without_key_is_one_line_and_exit_1(client):
    import io

    from service.api.examples import UPLOAD_EXAMPLES
    from service.cli import submit
    from service.db.engine import unit_of_work
    from service.keys import create_key

    with unit_of_work() as db:
        create_key(db, site="default", name="ops", roles=["admin"], created_by="test")
    err = io.StringIO()
    body = json.dumps(UPLOAD_EXAMPLES["multilateration.selfcal"]["value"]).encode()
    assert submit(client, body, out=io.StringIO(), err=err) == 1
    line, = err.getvalue().strip().splitlines()
    assert "HTTP 401 Unauthorized" in line and "API key" in line


def test_tables_are_sent_as_multipart(client, network, tmp_path):
    import io

    from service.api.examples import UPLOAD_EXAMPLES
    from service.cli import submit

    session = dict(UPLOAD_EXAMPLES["multilateration.selfcal"]["value"], network_id=network)
    session["data"] = dict(session["data"])
    rows = session["data"].pop("lengths")
    csv = "target,B1,B2,B3,B4\n" + "".join(f"P{i},{','.join(map(str, r))}\n"
                                          for i, r in enumerate(rows))
    code = submit(client, json.dumps(session).encode(), tables={"lengths": csv.encode()},
                  timeout=0, out=io.StringIO(), err=io.StringIO())
    assert code == 1  # not finished within 0 s: nothing runs the job here
    raw = client.get("/v1/jobs").json()["items"][0]
    stored = client.get(f"/v1/sessions/{raw['session_id']}").json()
    assert stored["content_type"].startswith("multipart/form-data")


# -- lvmcal keys ------------------------------------------------------------------------

def test_keys_create_list_revoke(env, capsys):
    assert main(["keys", "create", "--site", "plant-1", "--name", "Ops Admin",
                 "--role", "admin", "--role", "reviewer",
                 "--expires", "2099-01-01T00:00:00Z"]) == 0
    out, err = capsys.readouterr()
    key = out.strip()
    assert key.startswith("lvmcal_") and len(out.strip().splitlines()) == 1
    assert "cannot be shown again" in err and "roles=admin,reviewer" in err
    key_id = key.split("_")[1]
    assert main(["keys", "list", "--site", "plant-1"]) == 0
    listed = capsys.readouterr().out
    assert key_id in listed and "name='ops admin'" in listed and key not in listed
    assert main(["keys", "list", "--site", "elsewhere"]) == 0
    assert capsys.readouterr().out.strip() == "no API keys"
    assert main(["keys", "revoke", key_id]) == 0
    assert f"revoked {key_id}" in capsys.readouterr().out
    assert main(["keys", "revoke", "0000000000000000"]) == 1
    assert "not found" in capsys.readouterr().err


def test_keys_create_refuses_bad_input_in_one_line(env, capsys):
    assert main(["keys", "create", "--site", "Bad Site!", "--name", "x", "--role",
                 "admin"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "site" in err[0]
    assert main(["keys", "create", "--site", "p", "--name", "x", "--role", "admin",
                 "--expires", "2020-01-01T00:00:00Z"]) == 1  # in the past
    assert "expires_at" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # not a time at all: argparse's usage error
        main(["keys", "create", "--site", "p", "--name", "x", "--role", "admin",
              "--expires", "next week"])
    assert exc.value.code == 2


# -- serve / api refuse an open non-loopback bind ----------------------------------------

@pytest.fixture
def no_server(monkeypatch):
    """uvicorn.run and the workers' processes, recorded instead of started."""
    import signal
    import subprocess

    import uvicorn

    started = []
    monkeypatch.setattr(signal, "signal", lambda *a: None)  # serve's SIGTERM handler
    monkeypatch.setattr(uvicorn, "run", lambda *a, **kw: started.append(kw["host"]))
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **kw: pytest.fail("worker started"))
    return started


@pytest.mark.parametrize("cmd", ["api", "serve"])
def test_open_bind_of_a_public_address_is_refused(env, no_server, capsys, monkeypatch, cmd):
    monkeypatch.delenv("LVMCAL_ALLOW_OPEN", raising=False)
    extra = ["--no-worker"] if cmd == "serve" else []
    assert main([cmd, "--host", "0.0.0.0", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "refusing to serve 0.0.0.0 without API keys" in err[0]
    assert "--allow-open" in err[0] and no_server == []
    assert main([cmd, "--host", "0.0.0.0", "--allow-open", *extra]) == 0
    monkeypatch.setenv("LVMCAL_ALLOW_OPEN", "1")
    assert main([cmd, "--host", "0.0.0.0", *extra]) == 0
    monkeypatch.delenv("LVMCAL_ALLOW_OPEN")
    assert main([cmd, "--host", "127.0.0.1", *extra]) == 0  # loopback: open mode is fine
    assert no_server == ["0.0.0.0", "0.0.0.0", "127.0.0.1"]


def test_with_keys_a_public_address_is_served(env, no_server):
    from service.db.engine import unit_of_work
    from service.keys import create_key

    with unit_of_work() as db:
        create_key(db, site="default", name="ops", roles=["admin"], created_by="test")
    assert main(["api", "--host", "0.0.0.0"]) == 0 and no_server == ["0.0.0.0"]


def test_table_files_are_read_and_named(tmp_path, capsys):
    f = tmp_path / "s.json"
    f.write_text("{}")
    assert main(["submit", str(f), "--table", f"lengths={tmp_path / 'missing.csv'}"]) == 2
    assert "missing.csv" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["submit", str(f), "--table", "lengths.csv"])
    assert exc.value.code == 2 and "NAME=CSV" in capsys.readouterr().err
