# PPO epochs per update (the tuning grid's last dimension) on z-scored actions, at the quickstart's
# budget: structrl and gaussian at sigma 0.2 and actor lr 5e-6 with 2 and 8 epochs; the 4-epoch
# cells (the default) are pushcube-zscore's sigma 0.2 runs. The KL stop (target_kl 0.05) stays on,
# as in every tuned setting, so 8 epochs is 8 at most. One seed per cell, 103,680 env steps,
# held-out success on 50 episodes from seed 300000.
#   structrl sweep --spec experiments/pushcube-zscore-epochs.yaml
name: pushcube-zscore-epochs
checkpoint: docs/data/checkpoints/sft10z-PushCube-v1-seed0  # committed (its README.md)
train: {total_env_steps: 100000, eval_every: 5, eval_episodes: 20, tensorboard: false, ppo.actor_lr: 5.0e-6,
        sigma: 0.2}
heldout: {episodes: 50, seed: 300000}
seeds: [0]
grid:  # the last key varies fastest: both methods at each cell in turn
  ppo.epochs: [8, 2]
  method: [structrl, gaussian]
