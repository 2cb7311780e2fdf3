"""The annotator's signed cookie, admin authentication, CSRF origin checks, rate limits."""

from __future__ import annotations

import hmac
import threading
import time
from collections import defaultdict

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
