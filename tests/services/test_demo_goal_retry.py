"""The demo's goal against a gateway that is not ready yet (services.cli.demo.post_goal): a real HTTP server
on 127.0.0.1 answers POST /goals with the gateway's 503 ("no controller answered", Retry-After: 1) a few
times, then 201. The demo retries a 503 for a bounded time and raises anything else at once; on the code
before it, the first 503 ended the demo with a traceback (tests/deploy/test_wheel.py, once, on a loaded
machine: the goal was posted the moment the supervisor said every service was alive)."""

import http.server
import json
import threading
import urllib.error

import pytest

from services.cli.demo import post_goal


class _Gateway(http.server.BaseHTTPRequestHandler):
    answers: list[tuple[int, dict]] = []
    seen: list[dict] = []

    def do_POST(self) -> None:  # noqa: N802 (http.server's name)
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).seen.append({"auth": self.headers.get("Authorization"), "body": body})
        code, reply = type(self).answers.pop(0)
        raw = json.dumps(reply).encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(raw)))
        if code == 503:
            self.send_header("Retry-After", "0.1")
        self.end_headers()
        self.wfile.write(raw)

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def gateway():
    _Gateway.answers, _Gateway.seen = [], []
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Gateway)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}/goals"
    srv.shutdown()
    srv.server_close()


def test_a_503_is_retried_until_the_goal_is_taken(gateway, capsys):
    _Gateway.answers = [(503, {"detail": "no controller answered"})] * 3 + [(201, {"id": "abc", "status": "active"})]
    reply = post_goal(gateway, "tok", {"position": [1.0, 2.0, 0.5], "tolerance": 0.3}, retry_s=10.0)
    assert reply["id"] == "abc"
    assert len(_Gateway.seen) == 4
    assert all(s["auth"] == "Bearer tok" and s["body"]["position"] == [1.0, 2.0, 0.5] for s in _Gateway.seen)
    err = capsys.readouterr().err
    assert err.count("no controller answered") == 3 and "again in 0.1 s" in err


def test_other_errors_and_a_lasting_503_are_raised(gateway):
    _Gateway.answers = [(422, {"detail": [{"field": "position", "error": "outside the map"}]})]
    with pytest.raises(urllib.error.HTTPError) as e:
        post_goal(gateway, "tok", {"position": [99.0, 0.0, 0.0]}, retry_s=10.0)
    assert e.value.code == 422 and len(_Gateway.seen) == 1  # refused at once, not retried
    _Gateway.answers = [(503, {"detail": "no controller answered"})] * 50
    with pytest.raises(urllib.error.HTTPError) as e:
        post_goal(gateway, "tok", {"position": [1.0, 0.0, 0.0]}, retry_s=0.35)
    assert e.value.code == 503 and 2 <= len(_Gateway.seen) - 1 <= 6  # bounded: ~0.35 s of 0.1 s waits
