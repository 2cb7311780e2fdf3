"""The label calls answered outside FastAPI (server.hotpath): the same answers as the routes give.

Also the images: fetched with the lease and served from the server's memory; misses go to Redis."""

import time

from contract import keys
from server.images import ImageCache
from tests.utils.api import service_context


def test_cache_keeps_images_for_a_while_and_within_its_bytes():
    cache = ImageCache(max_bytes=25, keep_seconds=0.3)
    cache.put("q1", {"goal": b"g" * 10, "left": b"l" * 10})
    assert cache.get("q1", "goal") == b"g" * 10 and cache.get("q1", "right") is None
    cache.put("q2", {"goal": b"G" * 10})  # 30 bytes: the oldest (q1 goal) goes
    assert cache.get("q1", "goal") is None and cache.get("q1", "left") == b"l" * 10
    assert cache.size_bytes == 20
    cache.put("q2", {"goal": b"H" * 5})  # replacing an entry does not count it twice
    assert cache.size_bytes == 15 and cache.get("q2", "goal") == b"H" * 5
    time.sleep(0.35)
    assert cache.get("q2", "goal") is None and cache.size_bytes == 10
    off = ImageCache(max_bytes=0, keep_seconds=10)
    off.put("q", {"goal": b"x"})
    assert off.get("q", "goal") is None


def test_cache_drops_images_past_their_time_without_being_asked_for_them():
    """Images nobody asks for again leave at the next put once their time is up, so the cache holds
    what recent leases brought, not its bound's worth (crowd-abuse: RSS grew by 25% as the caches
    filled over the first two minutes)."""
    cache = ImageCache(max_bytes=1000, keep_seconds=0.2)
    cache.put("q1", {"goal": b"g" * 100, "left": b"l" * 100})
    time.sleep(0.25)
    cache.put("q2", {"goal": b"G" * 10})
    assert cache.size_bytes == 10 and cache.get("q2", "goal") == b"G" * 10


def test_leased_images_are_served_from_memory_and_misses_from_redis():
    with service_context(lease_seconds=5.0) as service:
        first, second = service.seed(n=2)
        annotator = service.new_annotator()
        body = annotator.get("/api/v1/experiments/exp-a/queries/next").json()
        leased = body["query_id"]
        other = second.query_id if leased == first.query_id else first.query_id
        # the Redis copies go (as after a FLUSHALL): the leased query's images still come from memory
        redis = service.broker.redis
        for q in (first, second):
            redis.delete(*[keys.image_key(service.settings.key_prefix, q.query_id, w) for w in ("goal", "left", "right")])
        for which in ("goal", "left", "right"):
            image = annotator.get(body[f"{which}_image_url"])
            assert image.status_code == 200 and image.content == f"\x89PNG-{which}".encode("latin-1")
            assert image.headers["content-type"] == "image/png" and "max-age" in image.headers["cache-control"]
        # a query never leased by this process is not in memory: the route reads Redis, and says 404
        missing = annotator.get(f"/api/v1/queries/{other}/images/left.png")
        assert missing.status_code == 404 and "expired" in missing.json()["detail"]
        # other methods are not answered from memory
        assert annotator.post(body["left_image_url"]).status_code == 405


def test_the_cache_can_be_turned_off():
    with service_context(lease_seconds=5.0, image_cache_mb=0) as service:
        (q,) = service.seed()
        annotator = service.new_annotator()
        body = annotator.get("/api/v1/experiments/exp-a/queries/next").json()
        assert annotator.get(body["goal_image_url"]).status_code == 200  # from Redis
        service.broker.redis.delete(keys.image_key(service.settings.key_prefix, q.query_id, "goal"))
        assert annotator.get(body["goal_image_url"]).status_code == 404


def test_hot_path_answers_match_the_contract_and_odd_requests_reach_fastapi():
    with service_context(lease_seconds=5.0) as service:
        (q,) = service.seed()
        annotator = service.new_annotator()
        body = annotator.get("/api/v1/experiments/exp-a/queries/next").json()
        assert set(body) == {"query_id", "goal_image_url", "left_image_url", "right_image_url",
                             "lease_expires_at", "progress"}
        assert body["lease_expires_at"].endswith("Z") or body["lease_expires_at"].endswith("+00:00")
        url = f"/api/v1/queries/{q.query_id}/label"
        # not JSON by its content type: FastAPI's own 422 (a list of errors), nothing stored
        odd = annotator.post(url, content=b'{"choice": "left"}', headers={"content-type": "text/plain"})
        assert odd.status_code == 422 and isinstance(odd.json()["detail"], list)
        unknown = annotator.post(url, json={"choice": "up"})
        assert unknown.status_code == 422 and unknown.json()["detail"][0]["loc"][-1] == "choice"
        # no or a forged cookie: FastAPI's 401, for the answer and the next query alike
        stranger = service.new_annotator()
        stranger.cookies.clear()
        assert stranger.post(url, json={"choice": "left"}).status_code == 401
        assert stranger.get("/api/v1/experiments/exp-a/queries/next").status_code == 401
        stranger.cookies.set("huge_annotator", "forged.value.sig")
        assert stranger.post(url, json={"choice": "left"}).json()["detail"].startswith("no valid annotator")
        # the real answer, then a second one: 201 then the service's 409, both {"detail"} shaped
        first = annotator.post(url, json={"choice": "left", "response_ms": 900})
        assert first.status_code == 201 and set(first.json()) == {"label_id"}
        again = annotator.post(url, json={"choice": "left"})
        assert again.status_code == 409 and again.json() == {"detail": "you have already answered this query"}
        empty = annotator.get("/api/v1/experiments/exp-a/queries/next")
        assert empty.status_code == 204 and empty.content == b""
        # a name that is not a slug is FastAPI's 422; an unknown slug the service's 404
        assert annotator.get("/api/v1/experiments/Not_A_Slug/queries/next").status_code == 422
        assert annotator.get("/api/v1/experiments/nope/queries/next").json() == {"detail": "no experiment named 'nope'"}


def test_the_last_annotator_cookie_counts_as_in_fastapi():
    with service_context(lease_seconds=5.0) as service:
        service.seed(n=2)
        first, second = service.new_annotator(), service.new_annotator()
        cookie = lambda c: c.cookies.get("huge_annotator")  # noqa: E731
        both = f"huge_annotator={cookie(first)}; huge_annotator={cookie(second)}"
        raw = service.new_annotator()
        raw.cookies.clear()
        got = raw.get("/api/v1/experiments/exp-a/queries/next", headers={"cookie": both})
        me = second.get("/api/v1/annotators/me").json()
        assert got.status_code == 200 and me["done"] == 0
        answered = raw.post(f"/api/v1/queries/{got.json()['query_id']}/label", json={"choice": "left"},
                            headers={"cookie": both})
        assert answered.status_code == 201
        assert second.get("/api/v1/annotators/me").json()["done"] == 1
        assert first.get("/api/v1/annotators/me").json()["done"] == 0
