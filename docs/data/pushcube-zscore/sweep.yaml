# PPO from the 10-demo SFT checkpoint with z-scored actions, where sigma is in units of the demos'
# per-dimension spread (the paper's normalised action space), against the controller-unit runs of
# pushcube-tuning / pushcube-five-way, where sigma 0.05-0.1 is 0.6-10x the demos' own motion per
# dimension. One seed per cell first, the same 103,680-env-step budget and actor lr 5e-6 for every
# cell. Held-out success on 50 episodes from seed 300000.
#   structrl sweep --spec experiments/pushcube-zscore.yaml
name: pushcube-zscore
checkpoint: docs/data/checkpoints/sft10z-PushCube-v1-seed0  # committed (its README.md)
train: {total_env_steps: 100000, eval_every: 5, eval_episodes: 20, tensorboard: false, ppo.actor_lr: 5.0e-6}
heldout: {episodes: 50, seed: 300000}
seeds: [0]
grid:
  method: [structrl, gaussian]
  sigma: [0.2, 0.1, 0.3]  # 0.3 added later (its runs name their commit)
