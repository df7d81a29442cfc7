# The paper's ablation d: the number of Euler steps T of the decoder during RL (the SFT checkpoint
# was trained with T = 4), for structrl at its tuned setting from experiments/pushcube-zscore.yaml (sigma 0.2 in units of the
# demos' spread, actor lr 5e-6), 3 seeds,
# 100k env steps each.
#   structrl sweep --spec experiments/pushcube-denoise-steps.yaml
name: pushcube-denoise-steps
checkpoint: docs/data/checkpoints/sft10z-PushCube-v1-seed0  # committed (its README.md)
train: {total_env_steps: 100000, eval_every: 4, eval_episodes: 20, tensorboard: false, sigma: 0.2,
        ppo.actor_lr: 5.0e-6}
heldout: {episodes: 50, seed: 300000}
seeds: [0, 1, 2]
grid:
  method: [structrl]
  denoise_steps: [2, 3, 4, 5]
compare: [[structrl-denoise_steps2, structrl-denoise_steps4], [structrl-denoise_steps3, structrl-denoise_steps4],
          [structrl-denoise_steps5, structrl-denoise_steps4]]
