# Issue-16 tuning grid, stage 1: actor lr x base sigma for the action-space methods, one seed per
# cell, the same 50k-env-step budget for every cell, from the README's 10-demo SFT checkpoint.
# Pick each method's cell by held-out success (50 episodes from seed 300000).
#   structrl sweep --spec experiments/pushcube-tuning.yaml
name: pushcube-tuning
checkpoint: runs/sft10/PushCube-v1/checkpoints/latest
train: {total_env_steps: 50000, eval_every: 3, eval_episodes: 20, tensorboard: false}
heldout: {episodes: 50, seed: 300000}
seeds: [0]
grid:  # the last key varies fastest: both methods at each cell in turn
  ppo.actor_lr: [1.0e-4, 2.0e-5, 5.0e-6]
  sigma: [0.1, 0.2, 0.05]
  method: [gaussian, structrl]
