"""The annotator's signed cookie, admin authentication, the hosts the server answers to, the
security headers of every response, rate limits."""

from __future__ import annotations

import hmac
import ipaddress
import threading
import time
from collections import defaultdict
from collections.abc import Iterable

from itsdangerous import BadSignature, URLSafeTimedSerializer

ANNOTATOR_COOKIE = "huge_annotator"
ADMIN_COOKIE = "huge_admin"
COOKIE_MAX_AGE = 60 * 60 * 24 * 30


class CookieSigner:
    VERIFIED_MAX = 50_000  # cookies remembered as verified (per process), about 10 MB at most

    def __init__(self, secret: str):
        self._annotator = URLSafeTimedSerializer(secret, salt="huge-annotator")
        self._admin = URLSafeTimedSerializer(secret, salt="huge-admin")
        self._secret = secret.encode()
        # cookie -> (annotator id, when it expires): checking the HMAC and timestamp on every
        # request cost about a twentieth of the server's CPU under load; a cookie verified once
        # stays valid until its max age, so it is checked once per process
        self._verified: dict[str, tuple[str, float]] = {}

    def annotator_cookie(self, annotator_id: str) -> str:
        return self._annotator.dumps(annotator_id)

    def annotator_id(self, cookie: str | None) -> str | None:
        if not cookie:
            return None
        known = self._verified.get(cookie)
        if known is not None and known[1] > time.time():
            return known[0]
        try:
            value, signed_at = self._annotator.loads(cookie, max_age=COOKIE_MAX_AGE, return_timestamp=True)
        except BadSignature:
            return None
        if len(self._verified) >= self.VERIFIED_MAX:
            self._verified.clear()
        self._verified[cookie] = (str(value), signed_at.timestamp() + COOKIE_MAX_AGE)
        return str(value)

    def completion_code(self, annotator_id: str) -> str:
        digest = hmac.new(self._secret, f"completion:{annotator_id}".encode(), "sha256").hexdigest()
        return digest[:10].upper()

    def admin_cookie(self) -> str:
        return self._admin.dumps("admin")

    def is_admin_cookie(self, cookie: str | None) -> bool:
        if not cookie:
            return False
        try:
            return self._admin.loads(cookie, max_age=60 * 60 * 12) == "admin"
        except BadSignature:
            return False


def token_matches(given: str | None, expected: str) -> bool:
    return given is not None and hmac.compare_digest(given.encode(), expected.encode())


class RateLimiter:
    """Fixed one-minute windows per key, in this process's memory."""

    def __init__(self, per_minute: int):
        self.per_minute = per_minute
        self._lock = threading.Lock()
        self._counts: dict[str, int] = defaultdict(int)
        self._window = int(time.time() // 60)

    def allow(self, key: str) -> bool:
        if self.per_minute <= 0:
            return True
        with self._lock:
            window = int(time.time() // 60)
            if window != self._window:
                self._counts.clear()
                self._window = window
            self._counts[key] += 1
            return self._counts[key] <= self.per_minute


class Hosts:
    """The Host header values this server answers to: loopback names, IP addresses, and the names
    given (the public origin's host, ``HUGE_ALLOWED_HOSTS``).

    Against DNS rebinding: a page on evil.example whose name is made to resolve to 127.0.0.1 (or a
    server on the visitor's network) sends ``Host: evil.example``, with a matching Origin, so only
    the Host tells it apart. An IP address cannot be rebound (a page at http://10.0.0.5 is that
    machine's own), so addresses are accepted, which keeps ``huge up --host 0.0.0.0`` reachable
    from a phone on the network."""

    LOOPBACK = frozenset({"localhost", "127.0.0.1", "::1"})
    REMEMBERED_MAX = 1024  # distinct Host values judged once per process (a client may send any)

    def __init__(self, names: Iterable[str] = ()):
        self.names = self.LOOPBACK | {name.lower().rstrip(".") for name in names}
        self._judged: dict[bytes, bool] = {}

    def allows(self, host: bytes) -> bool:
        known = self._judged.get(host)
        if known is None:
            if len(self._judged) >= self.REMEMBERED_MAX:
                self._judged.clear()
            known = self._judged[host] = self._allowed(host.decode("latin-1").lower())
        return known

    def _allowed(self, host: str) -> bool:
        if host.startswith("["):  # [v6 address]:port
            name, bracket, port = host[1:].partition("]")
            if not bracket or (port and not port.startswith(":")):
                return False
            port = port.removeprefix(":")
        else:
            name, _, port = host.partition(":")
        if port and not port.isdigit():
            return False
        name = name.rstrip(".")
        if name in self.names:
            return True
        try:
            ipaddress.ip_address(name)
        except ValueError:
            return False
        return True


CONTENT_SECURITY_POLICY = ("default-src 'self'; img-src 'self' data:; frame-ancestors 'none'; form-action 'self'; "
                           "base-uri 'none'")
# FastAPI's /docs and /redoc pages load their scripts from a CDN and start them inline
DOCS_CONTENT_SECURITY_POLICY = ("default-src 'self'; script-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; "
                                "style-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net https://fonts.googleapis.com; "
                                "font-src 'self' https://fonts.gstatic.com; img-src 'self' data: https://fastapi.tiangolo.com; "
                                "worker-src 'self' blob:; frame-ancestors 'none'; form-action 'self'; base-uri 'none'")
HSTS_MAX_AGE = 365 * 24 * 3600


def security_headers(*, https: bool, policy: str = CONTENT_SECURITY_POLICY) -> list[tuple[bytes, bytes]]:
    """The headers every response carries (raw ASGI pairs, built once): no framing, no sniffing of
    content types, no Referer to another site (the labelling page's URL carries PROLIFIC_PID), and
    HSTS when the cookies are Secure (the server is reached over HTTPS).

    The Referer policy is ``same-origin``, not ``no-referrer``: under ``no-referrer`` browsers send
    ``Origin: null`` on the page's own form posts (the admin login), which the CSRF check must refuse."""
    headers = [(b"content-security-policy", policy.encode()), (b"x-content-type-options", b"nosniff"),
               (b"referrer-policy", b"same-origin")]
    if https:
        headers.append((b"strict-transport-security", f"max-age={HSTS_MAX_AGE}".encode()))
    return headers
