"""Answer parsing/validation, the re-ask loop, the scripted client and the response cache."""

from __future__ import annotations

import json
import time

import pytest

from vlmmpc.types import DrivingParams
from vlmmpc.vlm import (THETA_SCHEMA, AnswerError, CachedClient, ResponseCache, ScriptedClient, VLMProtocolError,
                        VLMRequest, VLMTimeout, VLMUnavailable, ask_theta, parse_theta, validate_and_clamp)
from vlmmpc.vlm.base import MAX_STORED_CHARS, truncate_text
from vlmmpc.vlm.fake import ScriptExhausted

GOOD = '{"N": 12, "Q": 1, "R": 2.5, "Q_h": 1.5, "v_d": 8.0, "h_d": 2.0}'
THETA = DrivingParams(N=12, Q=1.0, R=2.5, Q_h=1.5, v_d=8.0, h_d=2.0)
REQ = VLMRequest(system="sys", user="user prompt", json_schema=THETA_SCHEMA)


# ---------------------------------------------------------------------------------------------
# parsing
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("text", [
    GOOD,
    f"```json\n{GOOD}\n```",
    f"Step 1: rain, so slower.\nStep 5: longer headway.\nFinal answer: {GOOD} Hope this helps!",
    '{"reasoning": "wet road {careful}", "N": 12, "Q": 1, "R": 2.5, "Q_h": 1.5, "v_d": 8, "h_d": 2}',
    '{"parameters": {"N": 12, "Q": 1, "R": 2.5, "Qh": 1.5, "vd": 8.0, "hd": 2.0}}',
    "{'N': 12, 'Q': 1, 'R': 2.5, 'Q_h': 1.5, 'v_d': 8.0, 'h_d': 2.0,}",
    '{"N": "12", "Q": 1, "R": "2.5", "Q_h": 1.5, "v_d": "8.0", "h_d": 2.0}',
    "The parameters are [12, 1, 2.5, 1.5, 8.0, 2.0].",
    '{"N": 12.0, "Q": 1, "R": 2.5, "Q_h": 1.5, "v_d": 8.0, "h_d": 2.0}',
])
def test_parse_accepts_json_fences_prose_lists(text):
    th = parse_theta(text)
    assert th.as_list() == THETA.as_list() and isinstance(th.N, int)


@pytest.mark.parametrize("text, match", [
    ("", "empty"),
    ("   \n", "empty"),
    ("I think we should drive slowly.", "no JSON object"),
    ('{"N": 12, "Q": 1, "R": 2.5, "Q_h"', "truncated"),
    ('{"N": 12, "Q": 1, "R": 2.5}', "lacks Q_h, v_d, h_d"),
    ('{"N": 12, "Q": 1, "R": 2.5, "Q_h": 1.5, "v_d": "fast", "h_d": 2.0}', "v_d must be a number"),
    ('{"N": 12, "Q": 1, "R": 2.5, "Q_h": 1.5, "v_d": null, "h_d": 2.0}', "v_d must be a number"),
    ('{"N": 50, "Q": 1, "R": 2.5, "Q_h": 1.5, "v_d": 8, "h_d": 0.1}', r"N must be in \[5, 30\].*h_d must be"),
    ('{"N": 10.5, "Q": 1, "R": 2.5, "Q_h": 1.5, "v_d": 8, "h_d": 2}', "N must be an integer"),
    ('{"N": 10, "Q": 0, "R": 0, "Q_h": -1, "v_d": 25, "h_d": 2}', "Q must be > 0.*R must be.*Q_h.*v_d"),
    ("[12, 1, 2.5, 1.5, 8.0]", "no JSON object"),
])
def test_parse_rejects_with_a_message_for_the_model(text, match):
    with pytest.raises(AnswerError, match=match):
        parse_theta(text)


def test_v_max_is_respected():
    with pytest.raises(AnswerError, match="v_d"):
        parse_theta(GOOD, v_max=5.0)
    assert parse_theta(GOOD, v_max=8.0).v_d == 8.0


def test_a_one_megabyte_answer_is_handled_fast_and_stored_truncated():
    for big in ("x" * 1_000_000, "{" * 1_000_000, '{"reasoning": "' + "a" * 1_000_000 + '"}',
                "Reasoning " * 10_000 + GOOD):  # 100 kB of prose, then the answer
        t0 = time.perf_counter()
        try:
            parse_theta(big)
        except AnswerError:
            pass
        assert time.perf_counter() - t0 < 1.0
    assert parse_theta("Reasoning " * 10_000 + GOOD) == THETA
    client = ScriptedClient(["y" * 1_000_000] * 3)
    t0 = time.perf_counter()
    ans = ask_theta(client, REQ, retries=2)
    assert time.perf_counter() - t0 < 2.0
    assert ans.theta is None and ans.attempts == 3
    assert len(ans.raw_text) < MAX_STORED_CHARS + 200 and "truncated: 1000000 characters" in ans.raw_text
    assert ans.turns[0]["text_chars"] == 1_000_000
    assert len(client.requests[1].user) < 2000  # the re-ask quotes only a snippet


def test_truncate_text():
    assert truncate_text("abc") == "abc"
    t = truncate_text("a" * 30, 10)
    assert t.startswith("a" * 10) and "30 characters" in t


def test_validate_and_clamp():
    bad = DrivingParams(N=50, Q=0.0, R=12.0, Q_h=-1.0, v_d=30.0, h_d=0.1)
    with pytest.raises(AnswerError):
        validate_and_clamp(bad, v_max=20.0)
    th, clamped = validate_and_clamp(bad, v_max=20.0, mode="clamp")
    assert th.as_list() == [30, 1.0, 10.0, 0.0, 20.0, 0.5] and len(clamped) == 6
    assert th.validated(20.0) is th
    assert validate_and_clamp(THETA, v_max=20.0, mode="clamp") == (THETA, [])
    with pytest.raises(AnswerError, match="finite"):
        validate_and_clamp(DrivingParams(10, 1, 1, 1, float("nan"), 2), mode="clamp")


def test_schema_states_the_bounds():
    p = THETA_SCHEMA["properties"]
    assert p["N"] == {"type": "integer", "minimum": 5, "maximum": 30}
    assert p["h_d"]["minimum"] == 0.5 and p["v_d"]["maximum"] == 20.0 and p["R"]["exclusiveMinimum"] == 0
    assert set(THETA_SCHEMA["required"]) == set(DrivingParams.FIELDS)


# ---------------------------------------------------------------------------------------------
# ask_theta
# ---------------------------------------------------------------------------------------------


def test_ask_success_first_try():
    c = ScriptedClient([GOOD], latency_s=1.5)
    ans = ask_theta(c, REQ)
    assert ans.theta == THETA and ans.valid_first and ans.valid and ans.attempts == 1
    assert ans.total_latency_s == 1.5 and ans.turns[0]["error"] == "" and ans.error == ""
    assert ans.prompt_tokens == 100 and ans.completion_tokens == 20
    assert c.requests[0] is REQ


def test_ask_invalid_then_valid_reasks_with_the_error():
    bad = '{"N": 50, "Q": 1, "R": 2.5, "Q_h": 1.5, "v_d": 8, "h_d": 0.1}'
    c = ScriptedClient([bad, GOOD], latency_s=[1.0, 2.0])
    ans = ask_theta(c, REQ)
    assert not ans.valid_first and ans.valid and ans.attempts == 2 and ans.theta == THETA
    assert ans.total_latency_s == pytest.approx(3.0)
    second = c.requests[1].user
    assert second.startswith(REQ.user) and "N must be in [5, 30], got 50" in second and "h_d" in second
    assert c.requests[1].system == REQ.system and c.requests[1].json_schema == REQ.json_schema
    assert ans.turns[0]["error"] and not ans.turns[1]["error"]
    assert ans.prompt_tokens == 200


def test_ask_always_invalid_gives_none_after_retries_plus_one():
    c = ScriptedClient(["nope"] * 10)
    ans = ask_theta(c, REQ, retries=3)
    assert ans.theta is None and not ans.valid and not ans.valid_first and ans.attempts == 4
    assert len(c.requests) == 4 and "no JSON object" in ans.error
    assert ask_theta(ScriptedClient(["nope"]), REQ, retries=0).attempts == 1


@pytest.mark.parametrize("exc", [VLMTimeout("no answer within 60 s"), VLMUnavailable("refused"),
                                 VLMProtocolError("HTTP 500", 500)])
def test_ask_transport_error_ends_the_call(exc):
    c = ScriptedClient([exc, GOOD], latency_s=7.0)
    ans = ask_theta(c, REQ)
    assert ans.theta is None and ans.attempts == 1 and ans.transport_error
    assert type(exc).__name__ in ans.error and len(c.requests) == 1
    assert ans.total_latency_s == 7.0  # time the upper layer was busy


def test_ask_clamp_mode_records_clamping():
    c = ScriptedClient(['{"N": 50, "Q": 1, "R": 2.5, "Q_h": 1.5, "v_d": 8, "h_d": 0.1}'])
    ans = ask_theta(c, REQ, clamp=True)
    assert ans.valid and ans.theta.N == 30 and ans.theta.h_d == 0.5 and len(ans.clamped) == 2
    assert ans.attempts == 1 and ans.was_clamped


def test_a_clamped_answer_is_not_valid_on_the_first_attempt():
    # issue #10 item 6: N=50, v_d=35 is clamped into the bounds; that is a repair, so the
    # call is valid (the clamped θ is used) but not valid on the first attempt as answered
    c = ScriptedClient(['{"N": 50, "Q": 1, "R": 2.5, "Q_h": 1.5, "v_d": 35, "h_d": 2}'])
    ans = ask_theta(c, REQ, clamp=True, v_max=20.0)
    assert ans.valid and not ans.valid_first and ans.was_clamped
    assert ans.theta.N == 30 and ans.theta.v_d == 20.0 and len(ans.clamped) == 2
    # an answer inside the bounds is still valid first in clamp mode
    ok = ask_theta(ScriptedClient([GOOD]), REQ, clamp=True)
    assert ok.valid_first and not ok.was_clamped and ok.clamped == []


def test_scripted_client_exhaustion_is_loud():
    c = ScriptedClient([GOOD])
    c.complete(REQ)
    with pytest.raises(ScriptExhausted):
        c.complete(REQ)
    assert ScriptedClient([GOOD], cycle=True).complete(REQ).text == GOOD


# ---------------------------------------------------------------------------------------------
# cache
# ---------------------------------------------------------------------------------------------


def _img(tmp_path, name, data):
    p = tmp_path / name
    p.write_bytes(data)
    return str(p)


def test_cache_hit_miss_and_reopen(tmp_path):
    a, b = _img(tmp_path, "a.jpg", b"AAAA"), _img(tmp_path, "b.jpg", b"BBBB")
    a2 = _img(tmp_path, "a_copy.jpg", b"AAAA")  # same bytes, other name: same key
    db = tmp_path / "cache.sqlite"
    inner = ScriptedClient([GOOD, "second", "third", "fourth"], latency_s=[2.5, 3.5, 4.5, 5.5])
    c = CachedClient(inner, ResponseCache(db))
    req = VLMRequest(system="s", user="u", image=a, json_schema=THETA_SCHEMA, seed=1)
    r1 = c.complete(req)
    assert not r1.cached and r1.latency_s == 2.5
    r2 = c.complete(req)
    assert r2.cached and r2.text == GOOD and r2.latency_s == 2.5 and len(inner.requests) == 1
    assert c.complete(VLMRequest(system="s", user="u", image=a2, json_schema=THETA_SCHEMA, seed=1)).cached
    r3 = c.complete(VLMRequest(system="s", user="u", image=b, json_schema=THETA_SCHEMA, seed=1))
    assert not r3.cached and r3.text == "second"
    r4 = c.complete(VLMRequest(system="s", user="u", image=a, json_schema=THETA_SCHEMA, seed=2))
    assert not r4.cached and r4.text == "third"
    r5 = c.complete(VLMRequest(system="s", user="u", image=a, json_schema=None, seed=1))
    assert not r5.cached and r5.text == "fourth"
    assert (c.hits, c.misses) == (2, 4)
    c.cache.close()
    # reopened: a new process would see the same rows and the recorded latency
    again = CachedClient(ScriptedClient([]), ResponseCache(db))
    hit = again.complete(req)
    assert hit.cached and hit.text == GOOD and hit.latency_s == 2.5 and len(again.cache) == 4


def test_cache_key_covers_backend_model_and_sampling(tmp_path):
    from vlmmpc.vlm.cache import request_key

    base = VLMRequest(system="s", user="u")
    keys = {request_key("b", "m", base), request_key("b2", "m", base), request_key("b", "m2", base),
            request_key("b", "m", VLMRequest(system="s", user="u", temperature=0.7)),
            request_key("b", "m", VLMRequest(system="s", user="u", max_tokens=10)),
            request_key("b", "m", VLMRequest(system="s2", user="u"))}
    assert len(keys) == 6
    assert request_key("b", "m", base) == request_key("b", "m", VLMRequest(system="s", user="u", timeout_s=3))
    # two servers reporting the same model name do not share answers (issue #12 item 2)
    a = request_key("openai", "m", base, server="http://host-a:8000/v1")
    assert a != request_key("openai", "m", base, server="http://host-b:8000/v1")
    assert a == request_key("openai", "m", base, server="http://host-a:8000/v1/")
    assert request_key("openai", "m", base) != a


def test_transport_errors_are_not_cached(tmp_path):
    inner = ScriptedClient([VLMTimeout("slow"), GOOD])
    c = CachedClient(inner, ResponseCache(tmp_path / "c.sqlite"))
    with pytest.raises(VLMTimeout):
        c.complete(REQ)
    assert c.complete(REQ).text == GOOD and len(c.cache) == 1


def test_cached_replay_makes_ask_theta_deterministic(tmp_path):
    db = tmp_path / "c.sqlite"
    first = ask_theta(CachedClient(ScriptedClient(["bad", GOOD], latency_s=[1.25, 2.0]), ResponseCache(db)), REQ)
    replay = ask_theta(CachedClient(ScriptedClient([]), ResponseCache(db)), REQ)
    assert replay.cached and not first.cached
    assert replay.total_latency_s == first.total_latency_s == pytest.approx(3.25)
    assert replay.theta == first.theta and replay.attempts == 2
    assert json.dumps(replay.turns[0]["error"]) == json.dumps(first.turns[0]["error"])


def test_cached_clients_of_two_servers_do_not_share_answers(tmp_path):
    db = tmp_path / "r.sqlite"
    req = VLMRequest(system="s", user="u")
    a, b = ScriptedClient(["from a"]), ScriptedClient(["from b"])
    a.base_url, b.base_url = "http://127.0.0.1:8001/v1", "http://127.0.0.1:8002/v1"
    assert CachedClient(a, ResponseCache(db)).complete(req).text == "from a"
    hit_b = CachedClient(b, ResponseCache(db)).complete(req)
    assert hit_b.text == "from b" and not hit_b.cached
