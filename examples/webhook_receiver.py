"""A minimal webhook receiver, as an MES would run one: it checks each delivery's Standard
Webhooks signature with the subscription's secret, prints one line per event and answers
204; a delivery id seen before (a retry) is acknowledged again and not printed twice.

    WEBHOOK_SECRET=whsec_... python examples/webhook_receiver.py 8900 > events.log

A bad or missing signature answers 401, which lvmcal retries with back-off (and so would
a receiver that is down). Only the standard library and ``standardwebhooks``.
"""

from __future__ import annotations

import json
import os
import sys
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from standardwebhooks import Webhook, WebhookVerificationError

WEBHOOK = Webhook(os.environ["WEBHOOK_SECRET"])
SEEN: set[str] = set()


class Receiver(BaseHTTPRequestHandler):
    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        try:
            event = WEBHOOK.verify(body, dict(self.headers.items()))
        except WebhookVerificationError as exc:
            self.send_response(401)
            self.end_headers()
            print(f"refused: {exc}", file=sys.stderr, flush=True)
            return
        delivery = self.headers["webhook-id"]
        if delivery not in SEEN:
            SEEN.add(delivery)
            d = event["data"]
            subject = d.get("job_id") if event["type"].startswith("job.") else \
                f"version {d.get('number')}"
            print(json.dumps({"type": event["type"], "network": d["network_id"],
                              "subject": subject, "qa_verdict": d.get("qa_verdict")}),
                  flush=True)
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args) -> None:  # one line per event on stdout is enough
        pass


if __name__ == "__main__":
    port = int(sys.argv[1]) if len(sys.argv) > 1 else 8900
    ThreadingHTTPServer(("127.0.0.1", port), Receiver).serve_forever()
