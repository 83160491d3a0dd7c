"""A small service node: one Zenoh session of one service with its liveliness token, and the
process helpers every service main uses (signals, retry, reload loops)."""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from shared.wire.codec import ERROR_KIND, KINDS, REPLY_KIND, WireError, decode, decode_message, encode
from shared.wire.config import add_credentials, zenoh_config
from shared.wire.keys import Keys
from shared.wire.validate import validate

log = logging.getLogger("splatpilot.wire")

HEARTBEAT_S = 0.1  # default heartbeat period; $SPLATPILOT_HEARTBEAT_S overrides it (0: none)


def _payload_bytes(zbytes: Any) -> bytes:
    return zbytes.to_bytes() if hasattr(zbytes, "to_bytes") else bytes(zbytes)


MONITOR_HZ = 20.0  # the default rate of the monitor streams (Keys: sim/state_slow, ctrl/telemetry_slow)


class Decimator:
    """`due()` is true once per 1/hz slot, hz times a second on average (every call when hz is
    inf, never when hz <= 0): which loop messages also go on a monitor stream
    (ServiceNode.publish copy_to)."""

    def __init__(self, hz: float = MONITOR_HZ) -> None:
        if not hz == hz:  # nan
            raise ValueError("Decimator: hz must be a number, got nan")
        self.period = 0.0 if hz == float("inf") else (1.0 / hz if hz > 0 else float("inf"))
        self._next = float("-inf")

    def due(self, now: float | None = None) -> bool:
        if self.period == float("inf"):
            return False
        now = time.monotonic() if now is None else now
        if now < self._next:
            return False
        # slots of one period (the mean rate is hz, not less, when the calls come at a faster
        # fixed rate); after a pause the next slot starts from now: no burst of catch-up copies
        self._next = self._next + self.period if now - self._next < self.period else now + self.period
        return True


class ServiceNode:
    """One Zenoh session of one service, with its liveliness token (context manager).

        with ServiceNode("safety", Keys("r0"), zenoh_config(connect=[ep])) as node:
            node.subscribe(node.keys.sim_state, "sim.state", on_state)
            node.announce()            # alive once the subscriptions are in place
            ...

    Callbacks run on Zenoh's threads. A malformed message is counted in
    `bad_messages[key]` and logged (rate-limited), a callback that raises is counted
    in `callback_errors[key]` and logged with its traceback; neither reaches Zenoh.

    Heartbeat: once announced, a thread publishes `health/<name>` (kind "health") every
    `heartbeat_s` (default $SPLATPILOT_HEARTBEAT_S or 0.1 s; 0: none) with the node's loop
    counters, keys relative to `<prefix>/<robot>/`: `sent` (puts per key), `received`
    (valid messages per subscribed key, counted on arrival), `handled` (callbacks and
    query handlers that returned), and `gauges` (the service's own numbers, e.g. queue
    depths: `node.gauges[name] = callable`), and `degraded` ({reason kind: text}, e.g. "disk": a
    file write the service stopped; `node.degraded["disk"] = callable -> str | None`). The
    supervisor reads them to tell a stall (inputs arriving, no outputs) from an idle service
    (deploy/supervisor.py).
    """

    def __init__(
        self,
        name: str,
        keys: Keys | None = None,
        config: zenoh.Config | None = None,
        *,
        announce: bool = False,
        logger: logging.Logger | None = None,
    ) -> None:
        self.name = name
        self.keys = keys if keys is not None else Keys()
        self.keys.alive(name)  # validates the name
        self._config = config if config is not None else zenoh_config()
        self._announce_on_open = announce
        self.log = logger or logging.getLogger(f"splatpilot.{name}")
        self.session: zenoh.Session | None = None
        self.bad_messages: collections.Counter[str] = collections.Counter()
        self.callback_errors: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()
        self._last_warn: dict[str, float] = {}
        self._entities: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._token: zenoh.LivelinessToken | None = None
        self._alive: set[str] = set()
        self._watching = False
        self.sent: collections.Counter[str] = collections.Counter()
        self.received: collections.Counter[str] = collections.Counter()
        self.handled: collections.Counter[str] = collections.Counter()
        self.gauges: dict[str, Callable[[], float]] = {}
        # why the service runs degraded (e.g. "disk": a write it stopped), None while it is not
        self.degraded: dict[str, Callable[[], str | None]] = {}
        env_hb = os.environ.get("SPLATPILOT_HEARTBEAT_S")
        self.heartbeat_s = float(env_hb) if env_hb else HEARTBEAT_S
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None

    # -- lifetime
    def open(self) -> ServiceNode:
        if self.session is None:
            if json.loads(self._config.get_json("mode")) != "router":
                add_credentials(self._config, self.name)  # no-op when the config names a user
            self.session = zenoh.open(self._config)
            if self._announce_on_open:
                self.announce()
        return self

    def __enter__(self) -> ServiceNode:
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self._hb_stop.set()
        if self._hb_thread is not None and self._hb_thread is not threading.current_thread():
            self._hb_thread.join(2.0)
        self._hb_thread = None
        session, self.session = self.session, None
        if session is None:
            return
        try:
            session.close()  # type: ignore[no-untyped-call]  # undeclares every entity and the token
        finally:
            self._entities.clear()
            self._publishers.clear()
            self._token = None
            self._watching = False
            self._alive.clear()

    def _s(self) -> zenoh.Session:
        if self.session is None:
            raise RuntimeError(f"ServiceNode {self.name!r} is not open")
        return self.session

    def announce(self) -> None:
        """Declare the liveliness token `alive/<name>` (idempotent)."""
        if self._token is None:
            self._token = self._s().liveliness().declare_token(self.keys.alive(self.name))
        if self.heartbeat_s > 0 and self._hb_thread is None:
            self._hb_stop.clear()
            self._hb_thread = threading.Thread(target=self._heartbeat_loop, name=f"{self.name}-heartbeat",
                                               daemon=True)
            self._hb_thread.start()

    # -- heartbeat
    def _rel(self, key: str) -> str:
        head = self.keys.root + "/"
        return key[len(head):] if key.startswith(head) else key

    def health_body(self, seq: int = 0) -> dict[str, Any]:
        """The heartbeat body: counters per relative key, gauges (a gauge that raises is left out)."""
        with self._lock:
            sent = {self._rel(k): n for k, n in self.sent.items()}
            received = {self._rel(k): n for k, n in self.received.items()}
            handled = {self._rel(k): n for k, n in self.handled.items()}
        gauges: dict[str, float] = {}
        for name, fn in list(self.gauges.items()):
            try:
                value = float(fn())
            except Exception:
                continue
            if math.isfinite(value):
                gauges[name] = value
        degraded: dict[str, str] = {}
        for name, why in list(self.degraded.items()):
            try:
                reason = why()
            except Exception:
                continue
            if reason:
                degraded[name] = str(reason)[:200]
        return {"service": self.name, "seq": seq, "pid": os.getpid(), "t_wall": time.time(), "sent": sent,
                "received": received, "handled": handled, "gauges": gauges, "links": self.links(),
                "degraded": degraded}

    def links(self) -> dict[str, Any]:
        """This session's Zenoh id and the ids of the peers and routers it has a direct link to.

        Whether the loop's peers form a full mesh (each linked to the others directly, so the
        loop does not cross the router) is read from these."""
        session = self.session
        if session is None:
            return {"zid": None, "peers": [], "routers": []}
        try:
            info = session.info
            return {"zid": str(info.zid()), "peers": sorted(str(z) for z in info.peers_zid()),
                    "routers": sorted(str(z) for z in info.routers_zid())}
        except Exception:  # a closing session
            return {"zid": None, "peers": [], "routers": []}

    def _heartbeat_loop(self) -> None:
        key = self.keys.health(self.name)
        seq = 0
        while not self._hb_stop.wait(self.heartbeat_s):
            seq += 1
            try:
                payload = encode("health", self.health_body(seq))
                session = self.session
                if session is None:
                    return
                pub = self._publishers.get(key)
                if pub is None:
                    pub = session.declare_publisher(key, express=True)
                    self._publishers[key] = pub
                pub.put(payload)
            except Exception as e:  # a closing session: the loop ends with it
                if self.session is None:
                    return
                self.log.debug("%s: heartbeat failed: %s", self.name, e)

    def watch_health(self, callback: Callable[[dict[str, Any]], None]) -> zenoh.Subscriber[None]:
        """Call `callback(body)` for every heartbeat under `health/*` (kind "health")."""
        return self.subscribe(f"{self.keys.root}/health/*", "health", callback, count=False)

    @property
    def announced(self) -> bool:
        return self._token is not None

    # -- error accounting
    def _bad(self, key: str, err: Exception) -> None:
        with self._lock:
            self.bad_messages[key] += 1
            n = self.bad_messages[key]
            now = time.monotonic()
            warn = now - self._last_warn.get(key, -math.inf) >= 1.0
            if warn:
                self._last_warn[key] = now
        if warn:
            self.log.warning("%s: dropped malformed message on %s (%d so far): %s", self.name, key, n, err)

    def _callback_failed(self, key: str) -> None:
        with self._lock:
            self.callback_errors[key] += 1
        self.log.exception("%s: callback for %s raised", self.name, key)

    # -- pub/sub
    def subscribe(self, key: str, kind: str | None, callback: Callable[[dict[str, Any]], None], *,
                  count: bool = True) -> zenoh.Subscriber[None]:
        """Call `callback(body)` for each valid message of `kind` (None: any kind) on `key`
        (counted in `received[key]` on arrival and `handled[key]` once the callback returned)."""

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                body = decode(_payload_bytes(sample.payload), kind)
                validate(kind, body)  # types, shapes, finiteness, ranges (shared.wire.validate)
            except WireError as e:
                self._bad(key, e)
                return
            if count:
                with self._lock:
                    self.received[key] += 1
            try:
                callback(body)
            except Exception:
                self._callback_failed(key)
            if count:
                with self._lock:
                    self.handled[key] += 1

        sub = self._s().declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return sub

    def publish(self, key: str, kind: str, body: dict[str, Any], *, express: bool = False,
                copy_to: str | None = None) -> None:
        """Encode and put one message on `key` (a publisher per key is declared once); with
        `copy_to`, the same bytes on that key too, after `key` (a monitor stream's copy)."""
        payload = encode(kind, body)
        for k, fast in ((key, express), (copy_to, False)):
            if k is None:
                continue
            pub = self._publishers.get(k)
            if pub is None:
                pub = self._s().declare_publisher(k, express=fast)
                self._publishers[k] = pub
            pub.put(payload)
            with self._lock:
                self.sent[k] += 1

    def watch_alive(self, callback: Callable[[str, bool], None], *, history: bool = True) -> zenoh.Subscriber[None]:
        """Call `callback(service, alive)` as liveliness tokens under `alive/*` come and go."""

        def on_token(sample: zenoh.Sample) -> None:
            service = self.keys.service_of(str(sample.key_expr))
            if service is None:
                return
            up = sample.kind == zenoh.SampleKind.PUT
            with self._lock:
                (self._alive.add if up else self._alive.discard)(service)
            try:
                callback(service, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self._callback_failed(self.keys.alive_all)

        sub = self._s().liveliness().declare_subscriber(self.keys.alive_all, on_token, history=history)
        self._entities.append(sub)
        self._watching = True
        return sub

    def alive_services(self, timeout: float = 1.0) -> set[str]:
        """The services whose liveliness token is present now.

        After `watch_alive` this is the set the watcher tracks. Otherwise it is a blocking
        liveliness get, which can come back empty for a moment while the router updates
        its routes (seen with zenoh 1.10.2 right after a token appeared): poll it with a
        deadline, or prefer `watch_alive`.
        """
        if self._watching:
            with self._lock:
                return set(self._alive)
        names = set()
        for reply in self._s().liveliness().get(self.keys.alive_all, timeout=timeout):
            if reply.ok is not None:
                service = self.keys.service_of(str(reply.ok.key_expr))
                if service:
                    names.add(service)
        return names

    # -- queries
    def queryable(
        self,
        key: str,
        handler: Callable[[dict[str, Any]], dict[str, Any]],
        *,
        kind: str | None = None,
        reply_kind: str = REPLY_KIND,
    ) -> zenoh.Queryable[None]:
        """Answer gets on `key`: `handler(request_body) -> reply_body`.

        The reply goes out as `reply_kind` with "ok": True added unless the handler set
        "ok". A malformed request (counted in bad_messages) or a handler that raises is
        answered with an ERROR_KIND reply {"ok": False, "error": "..."}.
        """

        def on_query(query: zenoh.Query) -> None:
            try:
                payload = query.payload
                try:
                    body = decode(_payload_bytes(payload), kind) if payload is not None else None
                    if body is None:
                        if kind is not None and KINDS.get(kind):
                            raise WireError(f"{kind}: empty request")
                        body = {}
                    validate(kind, body)
                except WireError as e:
                    self._bad(key, e)
                    query.reply(key, encode(ERROR_KIND, {"ok": False, "error": f"malformed request: {e}"}))
                    return
                with self._lock:
                    self.received[key] += 1
                try:
                    result = handler(body)
                    if not isinstance(result, dict):
                        raise TypeError(f"handler returned {type(result).__name__}, expected dict")
                    reply = encode(reply_kind, result if "ok" in result else {"ok": True, **result})
                except Exception as e:
                    self._callback_failed(key)
                    reply = encode(ERROR_KIND, {"ok": False, "error": f"{type(e).__name__}: {e}"})
                query.reply(key, reply)
                with self._lock:
                    self.handled[key] += 1
            except Exception:
                self._callback_failed(key)
            finally:
                # Finalise now: an exception's traceback would otherwise keep the query alive
                # until the cycle collector runs, and the getter would wait for its timeout.
                query.drop()  # type: ignore[no-untyped-call]

        q = self._s().declare_queryable(key, on_query)
        self._entities.append(q)
        return q

    def get(
        self,
        key: str,
        kind: str,
        body: dict[str, Any],
        timeout: float = 1.0,
        *,
        reply_kind: str | None = None,
    ) -> list[dict[str, Any]]:
        """Send a query and return the decoded reply bodies (blocking, up to `timeout` s).

        An empty list means no queryable answered (in time). A queryable's error reply
        comes back as {"ok": False, "error": ...}; malformed replies (or, with
        `reply_kind`, replies of another kind) are counted in bad_messages[key] and left
        out, and so are Zenoh-level errors such as a timeout (logged).
        """
        out: list[dict[str, Any]] = []
        replies = self._s().get(key, payload=encode(kind, body), timeout=timeout)
        for reply in replies:
            sample = reply.ok
            if sample is None:  # a Zenoh-level error (e.g. "Timeout"); our queryables never reply_err
                err = reply.err
                text = _payload_bytes(err.payload).decode("utf-8", "replace") if err is not None else "?"
                self.log.warning("%s: get on %s: %s", self.name, key, text)
                continue
            try:
                got_kind, reply_body = decode_message(_payload_bytes(sample.payload))
                if reply_kind is not None and got_kind not in (reply_kind, ERROR_KIND):
                    raise WireError(f"wrong kind: expected {reply_kind!r}, got {got_kind!r}")
            except WireError as e:
                self._bad(key, e)
                continue
            out.append(reply_body)
        return out


def stop_on_signals(stop: threading.Event | None = None) -> threading.Event:
    """The stop event of a service's main(): SIGINT/SIGTERM set it when run as the main thread
    (tests that call main() in a thread pass their own event and no handler is installed)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        import signal
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    return stop


def retry_until_ready(fn: Callable[[], Any], timeout_s: float, stop: threading.Event, what: str,
                      logger: logging.Logger) -> Any:
    """Call `fn` until it succeeds (a peer such as the map store may still be loading),
    waiting 0.5 s between tries; re-raise its error after `timeout_s` or once `stop` is set."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return fn()
        except Exception as e:
            if time.monotonic() > deadline or stop.is_set():
                raise
            logger.info("waiting for %s (%s)", what, e)
            stop.wait(0.5)


def run_on_event(event: threading.Event, stop: threading.Event, fn: Callable[[], Any],
                 failed: Callable[[], str], logger: logging.Logger, retry_s: float | None = None) -> int:
    """Call `fn` each time `event` is set, until `stop`; a failure is logged (the message from
    `failed()`) and the loop goes on, so a bad update leaves the previous state in place.

    With `retry_s`, a failed call is made again after `retry_s` without waiting for the next
    event (a fail-closed reader, e.g. the controller's shield map, must not wait for the next
    map notice to recover), and the failures are logged the first time and every 60th after.
    An event set while `fn` runs makes it run once more. Returns the number of failures."""
    failures = 0
    while not stop.is_set():
        if not event.wait(0.2):
            continue
        event.clear()
        try:
            fn()
        except Exception:
            failures += 1
            if retry_s is None:
                logger.exception(failed())
                continue
            if failures == 1 or failures % 60 == 0:
                logger.warning("%s (%d failures, retrying every %.1f s)", failed(), failures, retry_s, exc_info=True)
            stop.wait(retry_s)
            event.set()
    return failures


