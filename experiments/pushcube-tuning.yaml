# Tuning grid, stage 1: actor lr x base sigma for the two action-space methods (the paper's
# ablation a is the sigma axis), one seed per cell, the same 50k-env-step budget for every cell,
# from the README's 10-demo SFT checkpoint. Each method's cell is picked by held-out success
# (50 episodes from seed 300000, disjoint from the training-time evaluation seeds 100000+).
# actor lr 1e-4 is run at sigma 0.1 only: both methods fell to 0-4 % there.
#   structrl sweep --spec experiments/pushcube-tuning.yaml
name: pushcube-tuning
checkpoint: runs/sft10/PushCube-v1/checkpoints/latest
train: {total_env_steps: 50000, eval_every: 3, eval_episodes: 20, tensorboard: false}
heldout: {episodes: 50, seed: 300000}
seeds: [0]
arms:
  - {method: gaussian, ppo.actor_lr: 1.0e-4, sigma: 0.1}
  - {method: structrl, ppo.actor_lr: 1.0e-4, sigma: 0.1}
grid:  # the last key varies fastest: both methods at each cell in turn
  sigma: [0.05, 0.1, 0.2]
  ppo.actor_lr: [2.0e-5, 5.0e-6]
  method: [gaussian, structrl]
