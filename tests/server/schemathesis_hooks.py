"""Schemathesis hooks for tests/server/test_schemathesis.py (loaded by its config's `hooks`).

The admin login takes the token in a form field, which no header can supply: half of the
generated bodies carry the real token (from SCHEMATHESIS_ADMIN_TOKEN), so that the login's
success path is exercised as well as its refusals.
"""

from __future__ import annotations

import os

import schemathesis


@schemathesis.hook("map_body").apply_to(path="/admin/login", method="POST")
def the_real_token_half_of_the_time(ctx, body):
    if isinstance(body, dict) and len(repr(body)) % 2 == 0:
        return {**body, "token": os.environ["SCHEMATHESIS_ADMIN_TOKEN"]}
    return body
