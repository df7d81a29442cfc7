# Does the structured noise head f(h) learn anything? Its scale stayed at its initial value in every
# StructRL run at the default noise lr 1e-4: Adam moves each weight by at most ~lr per step, and a
# 50k-env-step run makes ~300 noise-head steps. Here the noise lr is raised 10x and 100x at the
# default cell (sigma 0.05, actor lr 5e-6), with the same budget as the tuning grid, against the
# default 1e-4 from the same (committed) checkpoint.
#   structrl sweep --spec experiments/pushcube-noise-lr.yaml
name: pushcube-noise-lr
checkpoint: docs/data/checkpoints/sft10-PushCube-v1-seed0  # committed (its README.md)
train: {total_env_steps: 50000, eval_every: 3, eval_episodes: 20, tensorboard: false, sigma: 0.05,
        ppo.actor_lr: 5.0e-6}
heldout: {episodes: 50, seed: 300000}
seeds: [0]
grid:
  method: [structrl]
  ppo.noise_lr: [1.0e-2, 1.0e-3, 1.0e-4]
