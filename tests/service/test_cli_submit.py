"""``lvmcal submit`` explains itself: an unreachable service or an unreadable file is one
line and exit code 2 (not a traceback); --help documents --url and --timeout."""

from __future__ import annotations

import socket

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
