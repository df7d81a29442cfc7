"""An SFT run ended part-way, as a crash or a stop signal between two steps would end it."""

from __future__ import annotations

import pytest

from structrl.sft import SFTConfig, train_sft


class Interrupt(Exception):
    """Raised from the progress callback, so that the run ends right after one step."""


def interrupted_sft(cfg: SFTConfig, at_step: int) -> None:
    """Run `train_sft(cfg)` and end it with an exception as step `at_step` reports its progress."""

    def stop(progress) -> None:
        if progress.step == at_step:
            raise Interrupt

    with pytest.raises(Interrupt):
        train_sft(cfg, on_step=stop)
