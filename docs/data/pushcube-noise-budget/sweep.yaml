# Is App. D's budget regulariser what holds the structured noise scale at its base? In every
# StructRL run so far the learned per-group scales ended within a few per cent of sigma_base,
# also at 100x the default noise lr (pushcube-noise-lr). The budget term
# lambda_b (||sigma||_F - sigma_base sqrt(CD))^2 pulls the scale's norm back to the base; here it is
# switched off (lambda_b = 0) against its default 0.1, at the default noise lr and at 10x, from the
# z-scored checkpoint at the setting of pushcube-zscore's best cell (sigma 0.2, actor lr 5e-6), the
# same 103,680-env-step budget for every cell. One seed per cell. Held-out success on 50 episodes
# from seed 300000; the scales over training are `sigma_pos` / `sigma_rot` / `sigma_grip` in each
# run's history.jsonl (`structrl plot --metric sigma_pos`).
#   structrl sweep --spec experiments/pushcube-noise-budget.yaml
name: pushcube-noise-budget
checkpoint: docs/data/checkpoints/sft10z-PushCube-v1-seed0  # committed (its README.md)
train: {total_env_steps: 100000, eval_every: 5, eval_episodes: 20, tensorboard: false, sigma: 0.2,
        ppo.actor_lr: 5.0e-6}
heldout: {episodes: 50, seed: 300000}
seeds: [0]
grid:
  method: [structrl]
  ppo.regularizer.budget: [0.0, 0.1]
  ppo.noise_lr: [1.0e-4, 1.0e-3]
compare: [[structrl-budget0-noise_lr0.0001, structrl-budget0.1-noise_lr0.0001],
          [structrl-budget0-noise_lr0.001, structrl-budget0.1-noise_lr0.001]]
