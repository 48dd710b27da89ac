"""VLM clients for the upper layer (SPEC §4): protocol, parsing/validation, cache, backends."""

from vlmmpc.vlm.base import (THETA_SCHEMA, Answer, AnswerError, ThetaAnswer, VLMClient, VLMConfigError, VLMError,
                             VLMProtocolError, VLMRequest, VLMResponse, VLMTimeout, VLMUnavailable, ask, ask_theta,
                             parse_theta, theta_schema, truncate_text, validate_and_clamp)
from vlmmpc.vlm.cache import CachedClient, ResponseCache
from vlmmpc.vlm.fake import ScriptedClient
from vlmmpc.vlm.ollama import OllamaClient
from vlmmpc.vlm.openai_compat import OpenAICompatClient

__all__ = ["THETA_SCHEMA", "Answer", "AnswerError", "CachedClient", "OllamaClient", "OpenAICompatClient",
           "ResponseCache", "ScriptedClient", "ThetaAnswer", "VLMClient", "VLMConfigError", "VLMError",
           "VLMProtocolError", "VLMRequest", "VLMResponse", "VLMTimeout", "VLMUnavailable", "ask", "ask_theta",
           "parse_theta", "theta_schema", "truncate_text", "validate_and_clamp"]
