"""The annotator cookie: signed, verified once per process, and still refused once it is too old."""

import time

from server import security
from server.security import COOKIE_MAX_AGE, CookieSigner


def test_cookies_are_verified_once_and_expire(monkeypatch):
    signer = CookieSigner("secret-for-tests-0123456789abcdef")
    cookie = signer.annotator_cookie("a1")
    assert signer.annotator_id(cookie) == "a1"
    calls = []
    real_loads = signer._annotator.loads
    monkeypatch.setattr(signer._annotator, "loads", lambda *a, **k: calls.append(1) or real_loads(*a, **k))
    assert signer.annotator_id(cookie) == "a1" and calls == []  # remembered
    assert signer.annotator_id(cookie[:-2] + "xx") is None and calls == [1]  # a forged one is checked, and refused
    assert signer.annotator_id(None) is None and signer.annotator_id("") is None
    other = CookieSigner("another-secret-0123456789abcdefgh")
    assert other.annotator_id(cookie) is None  # signed with another key
    # past its max age the remembered cookie is refused too
    later = time.time() + COOKIE_MAX_AGE + 5
    monkeypatch.setattr(security.time, "time", lambda: later)
    assert signer.annotator_id(cookie) is None
