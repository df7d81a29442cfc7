"""The language side of the pi0 / pi0.5 prefix: prompt formats, state discretisation, tokenizers.

Prompt formats (openpi `models/tokenizer.py` `PaligemmaTokenizer.tokenize`):
- pi0: BOS + tokens(cleaned prompt) + tokens("\\n");
- pi0.5: BOS + tokens(f"Task: {cleaned}, State: {s_1 s_2 ...};\\nAction: "), with the (padded,
  normalised) state discretised into `bins` equal bins over [-1, 1] (values outside are clipped
  to the end bins).
"cleaned" strips the prompt and turns "_" and newlines into spaces. A prompt longer than the
token budget is an error here (openpi truncates with a warning), so a request can name it.

Tokenizers (`make_tokenizer`, from the config's JSON spec):
- {"kind": "words", "words": [...]}: a word-level vocabulary (the tiny presets'; built from the
  instruction strings by `word_vocabulary`). A word outside it is an error naming the word.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np
import torch

PAD_ID = 0
BOS_ID = 1
_SPECIALS = ("<pad>", "<bos>", "\n")
_WORD = re.compile(r"\w+|[^\w\s]|\n")


class Tokenizer(Protocol):
    """What the prefix needs from a tokenizer: text -> ids (no BOS), the BOS id, the vocab size."""

    bos_id: int
    vocab_size: int

    def encode(self, text: str) -> list[int]: ...


@dataclass(frozen=True)
class WordTokenizer:
    """Lower-cased words and punctuation marks, one id each; id 0 pads, id 1 is BOS, id 2 is "\\n"."""

    words: tuple[str, ...]  # the vocabulary after the specials

    bos_id: ClassVar[int] = BOS_ID

    def __post_init__(self) -> None:
        if len(set(self.words)) != len(self.words):
            raise ValueError("WordTokenizer.words has duplicates")
        object.__setattr__(self, "_ids", {w: i for i, w in enumerate((*_SPECIALS, *self.words))})

    @property
    def vocab_size(self) -> int:
        return len(_SPECIALS) + len(self.words)

    def encode(self, text: str) -> list[int]:
        ids = self._ids  # type: ignore[attr-defined]
        out = []
        for word in _WORD.findall(text.lower()):
            if word not in ids:
                raise ValueError(f"prompt word {word!r} is not in the tokenizer's vocabulary")
            out.append(ids[word])
        return out

    def spec(self) -> dict:
        return {"kind": "words", "words": list(self.words)}


def word_vocabulary(instructions: Iterable[str], *, pi05: bool, bins: int = 256) -> tuple[str, ...]:
    """The words of `instructions` (and, for pi0.5, of the prompt format and the state bins)."""
    words: list[str] = []
    texts = [clean_prompt(t) for t in instructions]
    if pi05:
        texts.append("task : , state : ; action :")
        words += [str(i) for i in range(bins)]
    for text in texts:
        words += [w for w in _WORD.findall(text.lower()) if w != "\n"]
    return tuple(dict.fromkeys(words))  # first occurrence order, no duplicates


def make_tokenizer(spec: dict) -> Tokenizer:
    """The tokenizer a config's JSON spec names."""
    kind = spec.get("kind")
    if kind == "words":
        return WordTokenizer(tuple(spec.get("words", ())))
    raise ValueError(f"Pi0Config.tokenizer: unknown tokenizer kind {kind!r}; known: words")


def clean_prompt(prompt: str) -> str:
    return prompt.strip().replace("_", " ").replace("\n", " ")


def discretize_state(state: np.ndarray, bins: int = 256) -> np.ndarray:
    """Bin index in [0, bins) of each value, bins of equal width over [-1, 1] (clipped outside)."""
    idx = np.floor((np.clip(state, -1.0, 1.0) + 1.0) * (bins / 2.0)).astype(np.int64)
    return np.clip(idx, 0, bins - 1)


def prompt_ids(tokenizer: Tokenizer, prompt: str, state: np.ndarray | None = None, *, bins: int = 256) -> list[int]:
    """Token ids of one prompt in the pi0 format (state None) or the pi0.5 format (state [S])."""
    text = clean_prompt(prompt)
    if state is None:
        return [tokenizer.bos_id, *tokenizer.encode(text), *tokenizer.encode("\n")]
    numbers = " ".join(str(int(i)) for i in discretize_state(state, bins))
    return [tokenizer.bos_id, *tokenizer.encode(f"Task: {text}, State: {numbers};\nAction: ")]


def tokenize_prompts(
    tokenizer: Tokenizer,
    prompts: Sequence[str],
    max_len: int,
    *,
    states: np.ndarray | None = None,
    bins: int = 256,
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, torch.Tensor]:
    """(tokens [B, max_len] long, mask [B, max_len] bool: True at real tokens), right-padded."""
    tokens = np.full((len(prompts), max_len), PAD_ID, dtype=np.int64)
    mask = np.zeros((len(prompts), max_len), dtype=bool)
    for b, prompt in enumerate(prompts):
        if not isinstance(prompt, str):
            raise ValueError(f"obs.prompt[{b}] must be a string, got {type(prompt).__name__}")
        ids = prompt_ids(tokenizer, prompt, None if states is None else states[b], bins=bins)
        if len(ids) > max_len:
            raise ValueError(f"obs.prompt[{b}] is {len(ids)} tokens, over the model's budget of {max_len}")
        tokens[b, : len(ids)] = ids
        mask[b, : len(ids)] = True
    return torch.from_numpy(tokens).to(device), torch.from_numpy(mask).to(device)
