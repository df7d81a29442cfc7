# The actor learning rate on z-scored actions, at the quickstart's budget. pushcube-tuning chose
# 5e-6 in controller units, where the exploring policy solved 6-16 % of its episodes; on z-scored
# actions it keeps most of its success (docs/RESULTS.md, "Noise in the demos' units"), so a larger
# step may now be safe. StructRL at sigma 0.2, seed 0, 103,680 env steps as in pushcube-zscore,
# whose structrl-sigma0.2-s0 run is the 5e-6 cell. Held-out success on 50 episodes from seed 300000.
#   structrl sweep --spec experiments/pushcube-zscore-lr.yaml
name: pushcube-zscore-lr
checkpoint: docs/data/checkpoints/sft10z-PushCube-v1-seed0  # committed (its README.md)
train: {total_env_steps: 100000, eval_every: 5, eval_episodes: 20, tensorboard: false, sigma: 0.2}
heldout: {episodes: 50, seed: 300000}
seeds: [0]
grid:
  ppo.actor_lr: [2.0e-5, 1.0e-5]
  method: [structrl]
