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
- {"kind": "tokenizer_json", "path": ..., "bos": "<bos>", "sha256": ...}: a local `tokenizer.json`
  (the `tokenizers` library's file, as PaliGemma's fast tokenizer ships; `import-checkpoint` copies
  it into the checkpoint), read with `tokenizers` directly: nothing is looked up on a hub. Its ids
  are taken without special tokens; BOS is the token named `bos`. A SentencePiece `.model` file
  (openpi's) is not read: sentencepiece is not a dependency.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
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


@dataclass(frozen=True)
class JsonTokenizer:
    """A `tokenizer.json` file read with the `tokenizers` library (no hub, no network).

    `sha256`, when given, must match the file (a checkpoint records the copy it was written with).
    A piece the tokenizer maps to its unknown token is an error naming the piece.
    """

    path: str
    bos: str = "<bos>"
    sha256: str | None = None
    bos_id: int = field(init=False)
    vocab_size: int = field(init=False)

    def __post_init__(self) -> None:
        from tokenizers import Tokenizer as _Tokenizer  # a dependency of transformers

        from structrl.data.io import sha256_file

        file = Path(self.path)
        if not file.is_file():
            raise ValueError(f"Pi0Config.tokenizer.path: {file} is not a file")
        if self.sha256 is not None and sha256_file(file) != self.sha256:
            raise ValueError(f"Pi0Config.tokenizer.path: {file} does not match the checkpoint's sha256")
        try:
            tok = _Tokenizer.from_file(str(file))
        except Exception as e:  # tokenizers raises its own exception type for a malformed file
            raise ValueError(f"Pi0Config.tokenizer.path: {file} is not a tokenizer.json file: {e}") from None
        bos_id = tok.token_to_id(self.bos)
        if bos_id is None:
            raise ValueError(f"Pi0Config.tokenizer.bos: {file} has no token {self.bos!r}")
        unk = getattr(tok.model, "unk_token", None)
        object.__setattr__(self, "_tok", tok)
        object.__setattr__(self, "_unk_id", None if unk is None else tok.token_to_id(unk))
        object.__setattr__(self, "bos_id", bos_id)
        object.__setattr__(self, "vocab_size", tok.get_vocab_size(with_added_tokens=True))

    def encode(self, text: str) -> list[int]:
        try:
            enc = self._tok.encode(text, add_special_tokens=False)  # type: ignore[attr-defined]
        except Exception as e:
            raise ValueError(f"prompt {text!r} cannot be encoded by the tokenizer: {e}") from None
        unk = self._unk_id  # type: ignore[attr-defined]
        if unk is not None and unk in enc.ids:
            start, end = enc.offsets[enc.ids.index(unk)]  # the text it came from (its token is the unknown one)
            piece = text[start:end] or enc.tokens[enc.ids.index(unk)]
            raise ValueError(f"prompt piece {piece!r} is not in the tokenizer's vocabulary")
        return list(enc.ids)

    def spec(self) -> dict:
        return {"kind": "tokenizer_json", "path": self.path, "bos": self.bos, "sha256": self.sha256}


def make_tokenizer(spec: dict) -> Tokenizer:
    """The tokenizer a config's JSON spec names."""
    kind = spec.get("kind")
    if kind == "words":
        return WordTokenizer(tuple(spec.get("words", ())))
    if kind == "tokenizer_json":
        if "path" not in spec:
            raise ValueError("Pi0Config.tokenizer: a tokenizer_json spec needs a path")
        return JsonTokenizer(str(spec["path"]), bos=spec.get("bos", "<bos>"), sha256=spec.get("sha256"))
    raise ValueError(f"Pi0Config.tokenizer: unknown tokenizer kind {kind!r}; known: words, tokenizer_json")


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
