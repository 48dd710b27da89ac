"""Prompt generator of the upper layer (paper §2.2.4)."""

from vlmmpc.prompting.generator import (ACTION_HORIZONS, DEFAULT_TEMPLATE_DIR, EnvironmentLike, Prompt,
                                        PromptGenerator, PromptTemplateError)

__all__ = ["ACTION_HORIZONS", "DEFAULT_TEMPLATE_DIR", "EnvironmentLike", "Prompt", "PromptGenerator",
           "PromptTemplateError"]
