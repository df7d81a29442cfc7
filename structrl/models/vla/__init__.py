"""Flow VLAs: pi0 and pi0.5 (model families "pi0" and "pi05") on transformers' PaliGemma and Gemma.

`vla_preset("pi0-tiny", action_dim=..., state_dim=..., tokenizer=...)` gives a config; the model
registry builds it (`build_model("pi0", config)`). This package imports transformers only when a
model is built.
"""

from structrl.models.vla.config import VLA_PRESETS, GemmaSpec, Pi0Config, VisionSpec, preset_family, vla_preset
from structrl.models.vla.pi0 import Pi0Flow, Pi05Flow, PrefixContext, preprocess_images, time_embedding
from structrl.models.vla.prompt import WordTokenizer, make_tokenizer, tokenize_prompts, word_vocabulary

__all__ = [
    "VLA_PRESETS",
    "GemmaSpec",
    "Pi0Config",
    "Pi0Flow",
    "Pi05Flow",
    "PrefixContext",
    "VisionSpec",
    "WordTokenizer",
    "make_tokenizer",
    "preprocess_images",
    "preset_family",
    "time_embedding",
    "tokenize_prompts",
    "vla_preset",
    "word_vocabulary",
]
