"""Fourth audit (2026-12-21): what is done with the model's answer, and when a cached answer is
reused. Each test failed on the code before its fix:
- a unit written in an answer was dropped whatever key it was on ("h_d": "2 m" read as 2 s);
- the response cache key of the OpenAI-compatible client ignored the response format asked for
  (a `vlm.structured: json_object` run replayed the json_schema answers) and extra request fields;
- two GGUF files of one name (a requantized copy) shared their cached answers; so did two
  transformers models of one folder name, or one model at another dtype.
"""

from __future__ import annotations

import pytest

from vlmmpc.vlm import THETA_SCHEMA
from vlmmpc.vlm.base import AnswerError, VLMRequest, parse_theta
from vlmmpc.vlm.cache import CachedClient, ResponseCache

REQ = VLMRequest(system="sys", user="user prompt", json_schema=THETA_SCHEMA, seed=1)


def _answer(**vals) -> str:
    base = {"N": 10, "Q": 1, "R": 1, "Q_h": 1, "v_d": 5, "h_d": 2}
    base.update(vals)
    import json

    return json.dumps(base)


def test_a_value_in_its_own_unit_is_read():
    th = parse_theta(_answer(v_d="5 m/s", h_d="2 s"))
    assert (th.v_d, th.h_d) == (5.0, 2.0)


@pytest.mark.parametrize("key,value", [("h_d", "2 m"), ("h_d", "2 m/s"), ("v_d", "5 s"), ("v_d", "5 m"),
                                       ("N", "12 m/s"), ("Q", "1 s"), ("R", "1 m"), ("Q_h", "2 s")])
def test_a_value_in_another_unit_is_asked_again_not_reinterpreted(key, value):
    with pytest.raises(AnswerError, match=key):
        parse_theta(_answer(**{key: value}))


def _key(client, tmp_path) -> str:
    return CachedClient(client, ResponseCache(tmp_path / "c.sqlite")).key(REQ)


def test_the_response_format_and_extra_fields_are_part_of_the_cache_key(tmp_path):
    from vlmmpc.vlm.openai_compat import OpenAICompatClient

    url, model = "http://127.0.0.1:9/v1", "m"
    schema = _key(OpenAICompatClient(url, model, structured="json_schema"), tmp_path)
    assert _key(OpenAICompatClient(url, model, structured="json_object"), tmp_path) != schema
    assert _key(OpenAICompatClient(url, model, structured="none"), tmp_path) != schema
    assert _key(OpenAICompatClient(url, model, extra_body={"top_p": 0.5}), tmp_path) != schema
    assert _key(OpenAICompatClient(url, model), tmp_path) == schema  # the same request: a hit
    # the fallback to the schema inside json_object is the server's capability, not another request
    c = OpenAICompatClient(url, model)
    c.schema_format = "json_object_schema"
    assert _key(c, tmp_path) == schema


def test_two_gguf_files_of_one_name_do_not_share_answers(tmp_path):
    from vlmmpc.vlm.llamacpp import LlamaCppClient

    paths = []
    for folder, content in (("a", b"GGUF weights one"), ("b", b"GGUF weights two"), ("c", b"GGUF weights one")):
        (tmp_path / folder).mkdir()
        p = tmp_path / folder / "model.gguf"
        p.write_bytes(content)
        paths.append(p)
    keys = [_key(LlamaCppClient(p, n_threads=1), tmp_path) for p in paths]
    assert keys[0] != keys[1]  # another model
    assert keys[0] == keys[2]  # the same bytes elsewhere (a re-installed wheel): the same answers


def test_transformers_models_are_keyed_by_folder_and_dtype(tmp_path):
    from vlmmpc.vlm.hf import HFVisionClient

    (tmp_path / "x" / "llava").mkdir(parents=True)
    (tmp_path / "y" / "llava").mkdir(parents=True)
    a = _key(HFVisionClient(tmp_path / "x" / "llava", device="cpu", dtype="float32"), tmp_path)
    b = _key(HFVisionClient(tmp_path / "y" / "llava", device="cpu", dtype="float32"), tmp_path)
    c = _key(HFVisionClient(tmp_path / "x" / "llava", device="cpu", dtype="bfloat16"), tmp_path)
    assert len({a, b, c}) == 3
