"""Losses as pure functions of tensors: they return named terms and diagnostics and never step
an optimiser, log, or touch IO."""

from structrl.algos.ppo import PPOLossConfig, gae, ppo_loss

__all__ = ["PPOLossConfig", "gae", "ppo_loss"]
