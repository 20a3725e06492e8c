"""A gunicorn worker class that answers the latest photo in its event loop (issue 19).

`worker_class = "app.gunicorn_worker.PhotoWorker"` (gunicorn.conf.py's default, chosen by
measurement: bench/RESULTS.md, "Latest photo against nginx"). gunicorn stays the server —
master, forking, heartbeat, signals, reloads, config — and this class is one of its
workers: gthread's (it subclasses `gunicorn.workers.gthread.ThreadWorker`, a
`gunicorn.workers.base.Worker`), with its accept loop replaced.

The loop (selectors/epoll, one thread) reads every request head itself. A head that a
minimal, strict parser accepts — `GET|HEAD <path> HTTP/1.1`, tokens for header names, no
duplicate, folded or control-character header, no body (no Content-Length,
Transfer-Encoding or Expect), a Connection of `keep-alive` or `close` only — is offered to
the latest-photo fast path (`app/fastpath.py LatestPhotoFastPath.respond`,
`memory_only=True`): the same function the WSGI app runs under any worker, so the token
check, revocation bounds, validators, headers (security headers included) and the
fall-through to Flask are the same code. When it answers from memory (a cached token and
photo), the loop writes the answer itself: 304s and HEADs in one send, 200/206 bodies with
sendfile(2) from the photo's file, non-blocking, resumed when the socket drains.

Everything else — a head the parser refuses, a route other than the latest photo, a
photo or token not in memory, anything with a body — goes with its buffered bytes to the
thread pool (`threads`), where gunicorn's own parser and `ThreadWorker.handle_request`
run the whole WSGI app exactly as the gthread worker does (pre/post_request hooks, access
log, max_requests, sendfile, keep-alive). A connection comes back to the loop after each
such request, with whatever of the next request gunicorn's parser had read.

Beyond gthread:
- keep-alive idle connections close after `keepalive` s, as gthread's; a connection whose
  request head is incomplete after AVREG_HEADER_TIMEOUT_S (default 10 s) is answered 408
  and closed (gthread hands it to a thread that waits for the rest as long as it takes);
- a head larger than AVREG_MAX_HEAD_BYTES (default 32 KiB) is answered 431 and closed;
- pipelined requests are answered in order (gthread waits for the socket to be readable
  again and may leave a pipelined request unanswered until more bytes arrive).
Both errors are problem+json with the security headers, as the app's own.
- latest-photo requests that miss memory together (a token not verified in the last
  AUTH_CACHE_TTL_S, a photo not loaded) with the same token and path: one goes to the pool
  and fills memory, the others wait for it (at most AVREG_MISS_WAIT_S, default 1 s) and are
  answered from memory (`_wait`, `_release`).

Shutdown: SIGTERM (gunicorn's graceful stop) stops accepting, finishes the answers being
written and the requests in the thread pool within `graceful_timeout`, closes idle
keep-alive connections; SIGQUIT/SIGINT stop at once (gthread's `handle_quit`). The loop
calls `notify()` (the heartbeat) at least once a second, so `timeout` keeps its meaning.

The inline answers run no `pre_request`/`post_request` hooks (gunicorn.conf.py sets none);
gunicorn's access log, when `accesslog` is set, gets a line for each of them too. With TLS
configured in gunicorn (`certfile`), the worker runs gthread's loop unchanged.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import json
import os
import re
import selectors
import socket
import ssl
import time
from collections import deque
from types import SimpleNamespace
from typing import Any

from gunicorn import SERVER, http, util
from gunicorn.workers.gthread import ThreadWorker

from app.errors import PROBLEM_MIMETYPE, PROBLEM_TYPE_BASE
from app.headers import ALWAYS as SECURITY_HEADERS

MAX_HEAD = int(os.environ.get("AVREG_MAX_HEAD_BYTES", "32768"))
HEAD_TIMEOUT_S = float(os.environ.get("AVREG_HEADER_TIMEOUT_S", "10"))
_RECV = 16384
_SWEEP_S = 0.25  # how often idle and slow connections are looked at
# Parsed heads kept per process: VR clients repeat the same request (the fast path only
# reads the environ, so one parse serves every repeat).
_HEADS = 4096

# Field lines: an RFC 9110 token (no "_": gunicorn drops those), ":", a value without
# control characters (so no obs-fold, bare CR or LF), CRLF.
_FIELDS = re.compile(rb"(?:[!#$%&'*+.^`|~0-9A-Za-z-]+:[\t\x20-\x7e\x80-\xff]*\r\n)*\Z")
_TARGET = re.compile(rb"/[!$&'()*+,\-./0-9:;=?@A-Z_a-z~]*\Z")  # origin-form, no "%" or "#"
_REFUSED = ("HTTP_CONTENT_LENGTH", "HTTP_TRANSFER_ENCODING", "HTTP_EXPECT", "HTTP_UPGRADE")

READING, WRITING, POOLED, WAITING = 0, 1, 2, 3
# A latest-photo request that misses memory while another one with the same token and path is
# being answered by the pool waits for it (then is answered from memory) at most this long.
WAIT_S = float(os.environ.get("AVREG_MISS_WAIT_S", "1"))
_SLUGS = {431: "header-fields-too-large", 408: "request-timeout"}


class FileWrapperMarker:
    """Present in the loop's environ as `wsgi.file_wrapper`: the fast path then answers a
    local photo with an open file, which the loop sends with sendfile(2)."""


class Conn:
    __slots__ = (
        "sock",
        "fd",
        "client",
        "server",
        "buf",
        "state",
        "deadline",
        "head_started",
        "out",
        "file",
        "offset",
        "remaining",
        "close_after",
        "parser",
        "timeout",
        "initialized",
        "cfg",
        "resolving",
        "no_wait",
    )

    def __init__(self, cfg: Any, sock: socket.socket, client: Any, server: Any) -> None:
        self.cfg = cfg
        self.sock = sock
        self.fd = sock.fileno()
        self.client = client
        self.server = server
        self.buf = bytearray()
        self.state = READING
        self.deadline = 0.0  # keep-alive idle deadline (no byte of a next request yet)
        self.head_started = 0.0  # when the first byte of an incomplete head arrived
        self.out: memoryview | None = None  # head (and small body) left to send
        self.file: int | None = None  # the descriptor of the photo being sent
        self.offset = 0
        self.remaining = 0
        self.close_after = False
        # what ThreadWorker.handle_request reads from a connection
        self.parser: Any = None
        self.timeout: float | None = None
        self.initialized = True
        self.resolving: Any = None  # the miss this connection's pooled request fills
        self.no_wait = False  # the next miss goes to the pool (it has waited once)

    def close(self) -> None:
        if self.file is not None:
            os.close(self.file)
            self.file = None
        util.close(self.sock)


class PhotoWorker(ThreadWorker):
    """See the module docstring."""

    def init_process(self) -> None:
        self._conns: dict[int, Conn] = {}
        self._returned: deque[tuple[Conn, bool]] = deque()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._date_second = -1
        self._heads: dict[bytes, dict[str, Any]] = {}
        self._keys: dict[bytes, str] = {}
        # gunicorn's request limits (a head over one goes to its parser, which refuses it)
        cfg = self.cfg
        self._limit_line = cfg.limit_request_line if 0 < cfg.limit_request_line < 8190 else 8190
        self._limit_fields = (
            cfg.limit_request_fields if 0 < cfg.limit_request_fields < 32768 else 32768
        )
        self._limit_field_size = (
            cfg.limit_request_field_size if cfg.limit_request_field_size > 0 else 8190
        )
        self._date = ""
        self._keepalive = self.cfg.keepalive
        self._fast: Any = None
        self._accesslog = False
        # misses being filled by one pooled request: key → (since, connections waiting)
        self._waiting: dict[Any, tuple[float, list[Conn]]] = {}
        # keys whose misses memory did not fill (a bad token, bytes in S3): key → until when
        # their misses go to the pool without waiting
        self._unfillable: dict[Any, float] = {}
        self._handoffs: Any = None
        super().init_process()  # loads the app, then calls run()

    # ---- the loop ------------------------------------------------------------------------

    def run(self) -> None:
        app = self.wsgi
        extensions = getattr(app, "extensions", None)
        self._fast = extensions.get("latest_fast_path") if isinstance(extensions, dict) else None
        from services import metrics

        self._handoffs = metrics.instruments().photo_worker_handoffs
        cfg = self.cfg
        self._keepalive = cfg.keepalive  # read per answer; gunicorn's Config.__getattr__ is slow
        self._accesslog = bool(
            cfg.accesslog or cfg.logconfig or cfg.logconfig_dict or cfg.logconfig_json
        )
        if cfg.is_ssl:  # TLS in gunicorn: gthread's own loop, unchanged
            super().run()
            return
        poller = self.poller
        for listener in self.sockets:
            listener.setblocking(False)
            poller.register(listener, selectors.EVENT_READ, ("accept", listener.getsockname()))
        poller.register(self._wake_r, selectors.EVENT_READ, ("wake", None))
        next_sweep = time.monotonic() + _SWEEP_S
        accepting = True
        self.notify()
        while self.alive:
            full = self.nr_conns >= self.worker_connections
            if full == accepting:  # stop/start accepting at the connection limit
                accepting = not full
                for listener in self.sockets:
                    if accepting:
                        poller.register(
                            listener, selectors.EVENT_READ, ("accept", listener.getsockname())
                        )
                    else:
                        poller.unregister(listener)
            for key, mask in poller.select(1.0):
                kind, data = key.data
                if kind == "conn":
                    if mask & selectors.EVENT_WRITE:
                        self._on_writable(data)
                    else:
                        self._on_readable(data)
                elif kind == "accept":
                    self._accept(key.fileobj, data)
                else:
                    self._on_wake()
            now = time.monotonic()
            if now >= next_sweep:  # the heartbeat (a syscall) and timeouts, 4 times a second
                self.notify()
                self._sweep(now)
                if self._fast is not None:
                    self._fast.flush_metrics()  # the inline answers' counts (fastpath._defer)
                next_sweep = now + _SWEEP_S
                if not self.is_parent_alive():
                    break
        self._shutdown()

    def _accept(self, listener: Any, server: Any) -> None:
        for _ in range(64):  # accept what is queued, a bounded batch per wake-up
            try:
                sock, client = listener.accept()
            except OSError as e:
                if e.errno not in (errno.EAGAIN, errno.ECONNABORTED, errno.EWOULDBLOCK):
                    raise
                return
            sock.setblocking(False)
            if sock.family != socket.AF_UNIX:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = Conn(self.cfg, sock, client, server)
            conn.deadline = time.monotonic() + max(self.cfg.keepalive, 1)
            self._conns[conn.fd] = conn
            self.nr_conns += 1
            self.poller.register(sock, selectors.EVENT_READ, ("conn", conn))
            if self.nr_conns >= self.worker_connections:
                return

    def _on_readable(self, conn: Conn) -> None:
        try:
            data = conn.sock.recv(_RECV)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(conn)
            return
        if not data:
            self._drop(conn)
            return
        conn.buf += data
        self._serve(conn)

    def _serve(self, conn: Conn) -> None:
        """Answer the complete heads in the buffer, in order, until one goes to the pool,
        an answer waits for the socket to drain, or the buffer holds no complete head."""
        while conn.state == READING and conn.buf:
            buf = conn.buf
            end = buf.find(b"\r\n\r\n")
            if end < 0:
                if len(buf) > MAX_HEAD:
                    self._error(
                        conn,
                        431,
                        "Request header fields too large",
                        f"the request head is over {MAX_HEAD} bytes",
                    )
                elif not conn.head_started:
                    conn.head_started = time.monotonic()
                return
            if end + 4 > MAX_HEAD:
                self._error(
                    conn,
                    431,
                    "Request header fields too large",
                    f"the request head is over {MAX_HEAD} bytes",
                )
                return
            environ = None
            if self._fast is not None:
                environ = self._environ(bytes(buf[:end]))
            answer = None
            if environ is not None:
                try:
                    answer = self._fast.respond(environ, memory_only=True)
                except Exception:  # noqa: BLE001  (the full app answers, and reports)
                    self.log.exception("fast path failed in the event loop")
                    answer = None
            if answer is None:
                if environ is not None and self._wait(conn, environ):
                    return
                self._handoffs.labels("pooled").inc()
                self._to_pool(conn)
                return
            del buf[: end + 4]
            conn.head_started = 0.0
            self._respond(conn, environ, answer)

    # ---- the strict parser ---------------------------------------------------------------

    def _environ(self, head: bytes) -> dict[str, Any] | None:
        """`_parse`, remembered per head. A proxy's X-Request-ID (nginx: a new one on every
        request) is kept out of the key and added to a copy."""
        request_id = None
        at = head.find(b"\r\nX-Request-ID: ")
        if at >= 0:
            stop = head.find(b"\r\n", at + 2)
            stop = len(head) if stop < 0 else stop
            line = head[at + 2 : stop]
            if not _FIELDS.match(line + b"\r\n"):
                return None
            request_id = line[13:].strip(b" \t").decode("latin-1")
            head = head[:at] + head[stop:]
        environ = self._heads.get(head)
        if environ is None:
            environ = self._parse(head)
            if environ is None:
                return None
            if len(self._heads) >= _HEADS:
                self._heads.clear()
            self._heads[head] = environ
        if request_id is not None:
            if "HTTP_X_REQUEST_ID" in environ:
                return None  # two of them: the pool judges
            return {**environ, "HTTP_X_REQUEST_ID": request_id}
        return environ

    def _parse(self, head: bytes) -> dict[str, Any] | None:
        """The environ the fast path reads, for a plain head; None for anything else (the
        pool's gunicorn parser then judges it)."""
        line_end = head.find(b"\r\n")
        request_line = head if line_end < 0 else head[:line_end]
        if len(request_line) > self._limit_line:
            return None  # gunicorn's limits are gunicorn's to enforce (its 4xx answers)
        parts = request_line.split(b" ")
        if len(parts) != 3 or parts[2] != b"HTTP/1.1" or parts[0] not in (b"GET", b"HEAD"):
            return None
        if not _TARGET.match(parts[1]):
            return None
        target = parts[1].decode("ascii")
        path, _, query = target.partition("?")
        environ: dict[str, Any] = {
            "REQUEST_METHOD": parts[0].decode("ascii"),
            "PATH_INFO": path,
            "QUERY_STRING": query,
            "RAW_URI": target,
            "SERVER_PROTOCOL": "HTTP/1.1",
            "wsgi.file_wrapper": FileWrapperMarker,
            "avreg.file_span": True,  # the fast path answers a local photo with a FileSpan
        }
        if line_end < 0:
            return environ
        fields = head[line_end + 2 :]
        # one pass in C over every field line: token names, no folding or control bytes
        if not _FIELDS.match(fields + b"\r\n"):
            return None
        keys = self._keys
        lines = fields.split(b"\r\n")
        if len(lines) > self._limit_fields:
            return None
        for line in lines:
            if len(line) + 2 > self._limit_field_size:
                return None
            name, _, value = line.partition(b":")
            key = keys.get(name)
            if key is None:
                key = "HTTP_" + name.decode("ascii").upper().replace("-", "_")
                if len(keys) < 1024:
                    keys[name] = key
            if key in environ:
                return None  # a repeated header: gunicorn joins them, the pool judges
            environ[key] = value.strip(b" \t").decode("latin-1")
        for key in _REFUSED:
            if key in environ:
                return None
        connection = environ.get("HTTP_CONNECTION")
        if connection is not None:
            connection = connection.lower()
            if connection not in ("keep-alive", "close"):
                return None
            environ["avreg.close"] = connection == "close"
        return environ

    # ---- writing -------------------------------------------------------------------------

    def _http_date(self) -> str:
        now = time.time()
        second = int(now)
        if second != self._date_second:
            self._date_second = second
            self._date = util.http_date(second)
        return self._date

    def _respond(self, conn: Conn, environ: dict[str, Any], answer: tuple[str, list, Any]) -> None:
        """Write the fast path's answer framed as gunicorn frames it (gunicorn.http.wsgi
        Response: status line, Server, Date, Connection, the app's headers)."""
        status, headers, body = answer
        started = time.monotonic()
        self.nr += 1
        close = environ.get("avreg.close", False) or not self._keepalive or not self.alive
        if self.nr >= self.max_requests:
            if self.alive:
                self.log.info("Autorestarting worker after current request.")
                self.alive = False
            close = True
        head_only = environ["REQUEST_METHOD"] == "HEAD"
        length = None
        for name, value in headers:
            if name == "Content-Length":
                length = int(value)
        code = int(status[:3])
        chunked = False
        if length is None and not head_only and code not in (204, 304) and code >= 200:
            chunked = True  # gunicorn chunks an HTTP/1.1 answer without a length
        # gunicorn strips " \t" around values; the fast path's values carry none
        fields = "".join([f"{name}: {value}\r\n" for name, value in headers])
        connection = "close" if close else "keep-alive"
        encoding = "Transfer-Encoding: chunked\r\n" if chunked else ""
        out = (
            f"HTTP/1.1 {status}\r\nServer: {SERVER}\r\nDate: {self._http_date()}\r\n"
            f"Connection: {connection}\r\n{encoding}{fields}\r\n"
        ).encode("latin-1")
        file = None
        if head_only:
            if body is not None and not isinstance(body, bytes):
                os.close(body.fd)
        elif isinstance(body, bytes):
            if chunked:
                out += b"%X\r\n%s\r\n0\r\n\r\n" % (len(body), body) if body else b"0\r\n\r\n"
            else:
                out += body[:length] if length is not None else body
        elif body is not None:
            file = body
        conn.close_after = close
        if file is not None:
            conn.file = file.fd
            conn.offset = file.offset
            conn.remaining = (
                length if length is not None else os.fstat(file.fd).st_size - file.offset
            )
        conn.out = memoryview(out)
        if self._accesslog:
            self._log_access(conn, environ, status, headers, length, started)
        self._write(conn)

    def _write(self, conn: Conn) -> None:
        """Send what is left of the answer; on a full socket, wait for it to drain."""
        sock = conn.sock
        try:
            while conn.out is not None:
                flags = socket.MSG_MORE if conn.file is not None else 0
                sent = sock.send(conn.out, flags)
                if sent == len(conn.out):
                    conn.out = None
                else:
                    conn.out = conn.out[sent:]
            while conn.file is not None:
                if conn.remaining <= 0:
                    os.close(conn.file)
                    conn.file = None
                    break
                sent = os.sendfile(conn.fd, conn.file, conn.offset, conn.remaining)
                if sent == 0:  # the file shrank under us: the answer cannot be completed
                    conn.close_after = True
                    conn.remaining = 0
                    continue
                conn.offset += sent
                conn.remaining -= sent
        except (BlockingIOError, InterruptedError):
            if conn.state != WRITING:
                conn.state = WRITING
                self.poller.modify(sock, selectors.EVENT_WRITE, ("conn", conn))
            return
        except OSError:
            self._drop(conn)
            return
        # the answer is out
        if conn.close_after:
            self._drop(conn)
            return
        if conn.state == WRITING:
            conn.state = READING
            self.poller.modify(sock, selectors.EVENT_READ, ("conn", conn))
        conn.deadline = time.monotonic() + self._keepalive
        if conn.buf:
            self._serve(conn)  # a pipelined request

    def _on_writable(self, conn: Conn) -> None:
        self._write(conn)

    def _error(self, conn: Conn, status: int, title: str, detail: str) -> None:
        """A problem+json answer of the loop's own (431, 408), then close."""
        body = json.dumps(
            {
                "type": PROBLEM_TYPE_BASE + _SLUGS[status],
                "title": title,
                "status": status,
                "detail": detail,
                "errors": [{"field": "headers", "message": detail}],
            }
        ).encode()
        reason = {431: "REQUEST HEADER FIELDS TOO LARGE", 408: "REQUEST TIMEOUT"}[status]
        headers = [
            ("Content-Type", PROBLEM_MIMETYPE),
            ("Content-Length", str(len(body))),
            *SECURITY_HEADERS.items(),
        ]
        conn.buf.clear()
        self._respond(
            conn,
            {
                "REQUEST_METHOD": "GET",
                "avreg.close": True,
                "RAW_URI": "-",
                "SERVER_PROTOCOL": "HTTP/1.1",
            },
            (f"{status} {reason}", headers, body),
        )

    def _log_access(self, conn, environ, status, headers, length, started) -> None:  # noqa: ANN001
        """gunicorn's access log line for an inline answer (only when `accesslog` is set)."""
        environ = {
            "REMOTE_ADDR": conn.client[0] if isinstance(conn.client, tuple) else "-",
            **environ,
        }
        resp = SimpleNamespace(status=status, sent=length or 0, headers=headers)
        req = SimpleNamespace(
            headers=[
                (k[5:].replace("_", "-"), v) for k, v in environ.items() if k.startswith("HTTP_")
            ]
        )
        elapsed = dt.timedelta(seconds=time.monotonic() - started)
        self.log.access(resp, req, environ, elapsed)

    # ---- one request fills memory for the others ------------------------------------------

    def _wait(self, conn: Conn, environ: dict[str, Any]) -> bool:
        """A latest-photo request that memory could not answer (its token not verified in
        the last AUTH_CACHE_TTL_S, or its camera's photo not loaded): the first goes to the
        pool, which reads the database and fills memory; the others with the same token and
        path that arrive meanwhile wait for it (True), then are answered from memory
        (`_release`). Without this, 50 VR clients polling a worker that has just started,
        or whose cached token has just expired, each take a pool thread and a database read
        at once, and every answer of the worker waits behind them."""
        key = self._fast.memory_key(environ)
        if key is None:
            return False
        if conn.no_wait:
            conn.no_wait = False
            return False
        until = self._unfillable.get(key)
        if until is not None:
            if time.monotonic() < until:
                return False
            del self._unfillable[key]
        waiting = self._waiting.get(key)
        if waiting is None:
            self._waiting[key] = (time.monotonic(), [])
            conn.resolving = key
            return False
        waiting[1].append(conn)
        conn.state = WAITING
        self.poller.unregister(conn.sock)
        self._handoffs.labels("waited").inc()
        return True

    def _release(self, key: Any) -> None:
        """The request filling `key` is done (or took over WAIT_S): serve those waiting for
        it; one that misses again goes to the pool itself, and so do the key's misses for the
        next WAIT_S (memory cannot answer them: a refused token, a photo whose bytes are not
        a local file, an index not yet following events)."""
        waiting = self._waiting.pop(key, None)
        if waiting is None:
            return
        for conn in waiting[1]:
            if self._conns.get(conn.fd) is not conn:
                continue
            conn.state = READING
            conn.no_wait = True
            conn.deadline = time.monotonic() + self._keepalive
            self.poller.register(conn.sock, selectors.EVENT_READ, ("conn", conn))
            self._serve(conn)
            if not conn.no_wait:  # it missed again: `_wait` consumed the flag
                if len(self._unfillable) >= _HEADS:
                    self._unfillable.clear()
                self._unfillable[key] = time.monotonic() + WAIT_S
            conn.no_wait = False

    # ---- the thread pool -----------------------------------------------------------------

    def _to_pool(self, conn: Conn) -> None:
        conn.state = POOLED
        conn.head_started = 0.0
        self.poller.unregister(conn.sock)
        conn.sock.setblocking(True)
        future = self.tpool.submit(self._pooled, conn)
        self.futures.append(future)
        future.add_done_callback(self._pool_done)

    def _pooled(self, conn: Conn) -> tuple[Conn, bool]:
        """One request through gunicorn's parser and ThreadWorker.handle_request, as
        gthread's `handle`; returns whether the connection stays open."""
        parser = http.RequestParser(self.cfg, conn.sock, conn.client)
        parser.unreader.unread(bytes(conn.buf))
        conn.buf.clear()
        req = None
        keep = False
        try:
            req = next(parser)
            if not req:
                return conn, False
            keep = self.handle_request(req, conn)
            if keep:
                # the rest of this request's body, then what gunicorn read of the next one
                while req.body.read(65536):
                    pass
                conn.buf += parser.unreader.buf.getvalue()
        except http.errors.NoMoreData as e:
            self.log.debug("Ignored premature client disconnection. %s", e)
            keep = False
        except StopIteration as e:
            self.log.debug("Closing connection. %s", e)
            keep = False
        except ssl.SSLError as e:  # pragma: no cover  (TLS is gunicorn's own path)
            self.handle_error(req, conn.sock, conn.client, e)
            keep = False
        except OSError as e:
            if e.errno not in (errno.EPIPE, errno.ECONNRESET, errno.ENOTCONN):
                self.log.exception("Socket error processing request.")
            keep = False
        except Exception as e:  # noqa: BLE001  (gunicorn answers 400/431/500 itself)
            self.handle_error(req, conn.sock, conn.client, e)
            keep = False
        return conn, keep

    def _pool_done(self, future: Any) -> None:
        """In the pool's thread: hand the connection back to the loop."""
        if future.cancelled():
            return
        try:
            conn, keep = future.result()
        except Exception:  # noqa: BLE001
            return
        self._returned.append((conn, keep))
        with contextlib.suppress(OSError):  # BlockingIOError: a wake-up is already pending
            self._wake_w.send(b"x")

    def _on_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError):
            pass
        while self._returned:
            conn, keep = self._returned.popleft()
            resolved, conn.resolving = conn.resolving, None
            if not keep or not self.alive:
                self._drop(conn)
            else:
                conn.state = READING
                conn.sock.setblocking(False)
                conn.deadline = time.monotonic() + self.cfg.keepalive
                self.poller.register(conn.sock, selectors.EVENT_READ, ("conn", conn))
                if conn.buf:
                    self._serve(conn)
            if resolved is not None:
                self._release(resolved)
        while self.futures and self.futures[0].done():
            self.futures.popleft()
        if len(self.futures) > 1024:
            self.futures = deque(f for f in self.futures if not f.done())

    # ---- housekeeping --------------------------------------------------------------------

    def _drop(self, conn: Conn) -> None:
        if self._conns.pop(conn.fd, None) is None:
            return
        self.nr_conns -= 1
        if conn.state != POOLED:
            with contextlib.suppress(KeyError, ValueError, OSError):
                self.poller.unregister(conn.sock)
        conn.close()

    def _sweep(self, now: float) -> None:
        """Close idle keep-alive connections (after `keepalive` s) and answer 408 to heads
        still incomplete after AVREG_HEADER_TIMEOUT_S."""
        for key, (since, _) in list(self._waiting.items()):
            if now - since > WAIT_S:  # the pool is slow: those waiting go to it themselves
                self._release(key)
        for conn in list(self._conns.values()):
            if conn.state != READING:
                continue
            if conn.head_started:
                if now - conn.head_started > HEAD_TIMEOUT_S:
                    self._error(
                        conn,
                        408,
                        "Request timeout",
                        f"the request head was not complete within {HEAD_TIMEOUT_S:g} s",
                    )
            elif not conn.buf and now > conn.deadline:
                self._drop(conn)

    def _shutdown(self) -> None:
        """Graceful stop: no new connections; answers being written and requests in the
        pool get `graceful_timeout`; idle connections close now."""
        for listener in self.sockets:
            with contextlib.suppress(KeyError, ValueError):
                self.poller.unregister(listener)
            listener.close()
        for key in list(self._waiting):  # their requests are read: answer them
            self._release(key)
        deadline = time.monotonic() + self.cfg.graceful_timeout
        for conn in list(self._conns.values()):
            if conn.state == READING and not conn.buf:
                self._drop(conn)
        while time.monotonic() < deadline and any(c.state == WRITING for c in self._conns.values()):
            self.notify()
            for key, mask in self.poller.select(0.2):
                kind, data = key.data
                if kind == "conn" and mask & selectors.EVENT_WRITE:
                    self._on_writable(data)
                elif kind == "wake":
                    self._on_wake()
        self.tpool.shutdown(False)
        from concurrent import futures

        futures.wait(list(self.futures), timeout=max(0.0, deadline - time.monotonic()))
        for conn in list(self._conns.values()):
            self._drop(conn)
        if self._fast is not None:
            self._fast.flush_metrics()
        self.poller.close()
