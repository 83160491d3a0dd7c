"""Where the gateway is and how the operator commands talk to it: the `up` state file, the
target (URL, token, where they came from), HTTP requests with the gateway's token, and the
error (message and exit code) every command leaves with.

Where the gateway is (first match wins):
    1. --url / --token
    2. $SPLATPILOT_URL / $SPLATPILOT_TOKEN
    3. the state file `splatpilot up` writes: --state PATH, else $SPLATPILOT_STATE, else
       ./runs/up/up.json  {url, token, supervisor_pid, log_dir, graph}  (mode 0600).
       Its log dir also holds the supervisor's own `supervisor.state.json`.
    4. http://127.0.0.1:8080 (the graph's default port) with no token
"""

from __future__ import annotations

import json
import os
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from services.cli.paths import DEFAULT_LOG_DIR, STATE_NAME

DEFAULT_URL = "http://127.0.0.1:8080"


class CliError(Exception):
    """A message for the user and the exit code to leave with."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code


# ----------------------------------------------------------------------------- where


def state_path(explicit: str | None = None) -> Path:
    return Path(explicit or os.environ.get("SPLATPILOT_STATE") or DEFAULT_LOG_DIR / STATE_NAME)


def pid_alive(pid: int | None) -> bool:
    if not pid:
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie (exited, not yet reaped by its parent) is not running
        return Path(f"/proc/{int(pid)}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def read_state(explicit: str | None = None) -> dict | None:
    path = state_path(explicit)
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    state["_path"] = str(path)
    state["_running"] = pid_alive(state.get("supervisor_pid"))
    return state


def other_states(looked_at: Path) -> list[Path]:
    """State files of graphs started with `splatpilot up --log-dir runs/<dir>` (./runs/*/up.json) other
    than the one looked at, running ones first: where the user's graph may really be."""
    try:
        found = [p for p in Path("runs").glob(f"*/{STATE_NAME}") if p.resolve() != looked_at.resolve()]
    except OSError:
        return []
    live = {p: bool((st := read_state(str(p))) and st.get("_running")) for p in found}
    return sorted(found, key=lambda p: (not live[p], str(p)))


def state_hint(t: Target) -> str:
    """' (... --state runs/<dir>/up.json ...)' when the state file looked at is not the graph's, else ''."""
    if t.state_file is None:
        return ""
    others = other_states(t.state_file)
    if t.state_found and not others:
        return ""
    looked = f"{t.state_file}" + ("" if t.state_found else " (not there)")
    if not others:
        return f"; looked for the state file of `splatpilot up` at {looked}"
    alts = " or ".join(f"--state {p}" for p in others[:3])
    return (f"; looked for the state file of `splatpilot up` at {looked}, but a graph was started with another "
            f"--log-dir: pass {alts} (or set SPLATPILOT_STATE)")


@dataclass
class Target:
    url: str
    token: str | None
    source: str
    state_file: Path | None = None  # the `up` state file looked at (None: URL and token given explicitly)
    state_found: bool = False  # it exists and its supervisor runs


def resolve_target(url: str | None, token: str | None, state_file: str | None = None) -> Target:
    state = read_state(state_file)
    live = state if state and state.get("_running") else None
    if url or os.environ.get("SPLATPILOT_URL"):
        src = "--url" if url else "$SPLATPILOT_URL"
        url = url or os.environ["SPLATPILOT_URL"]
    elif live:
        url, src = live["url"], live["_path"]
    else:
        url, src = DEFAULT_URL, "default"
    token = token or os.environ.get("SPLATPILOT_TOKEN") or (live or {}).get("token")
    explicit = bool(src in ("--url", "$SPLATPILOT_URL") and token)
    return Target(url.rstrip("/"), token, src, None if explicit else state_path(state_file), live is not None)


# ----------------------------------------------------------------------------- HTTP


def request(t: Target, method: str, path: str, body: object = None, *, auth: bool = False,
            timeout: float = 10.0) -> tuple[int, object]:
    """(status, parsed JSON); raises CliError when the gateway cannot be reached."""
    headers = {"Content-Type": "application/json"}
    if auth:
        if not t.token:
            raise CliError("this needs the gateway token: pass --token, set SPLATPILOT_TOKEN, or start the graph "
                           "with `splatpilot up` (it saves the token in its state file)" + state_hint(t), 2)
        headers["Authorization"] = f"Bearer {t.token}"
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(t.url + path, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            status, raw = r.status, r.read()
    except urllib.error.HTTPError as e:
        status, raw = e.code, e.read()
    except (urllib.error.URLError, OSError) as e:
        reason = getattr(e, "reason", e)
        raise CliError(f"cannot reach the gateway at {t.url} ({reason}); is the graph up? Start it with "
                       f"`splatpilot up`, or pass --url / set SPLATPILOT_URL (found via {t.source})" + state_hint(t),
                       1) from None
    try:
        parsed = json.loads(raw) if raw else None
    except ValueError:
        parsed = raw.decode(errors="replace")
    if status == 401:
        raise CliError(f"the gateway at {t.url} refused the token (401); pass the right one with --token or "
                       f"SPLATPILOT_TOKEN (`splatpilot up` prints it)" + state_hint(t), 2)
    return status, parsed


def detail_text(body: object) -> str:
    if isinstance(body, dict):
        d = body.get("detail")
        if isinstance(d, list):
            return "; ".join(f"{e.get('field')}: {e.get('error')}" if isinstance(e, dict) else str(e) for e in d)
        if d is not None:
            return str(d)
    return str(body)


def fail_http(status: int, body: object, what: str) -> CliError:
    code = 2 if status in (400, 404, 409, 422) else 1
    return CliError(f"{what} failed (HTTP {status}): {detail_text(body)}", code)
