# The paper's ablation c: train-inference consistency of last-step replay, for structrl at its tuned
# setting from experiments/pushcube-zscore.yaml (sigma 0.2 in units of the
# demos' spread, actor lr 5e-6), 3 seeds, 100k env steps each.
#   structrl sweep --spec experiments/pushcube-consistency.yaml
name: pushcube-consistency
checkpoint: docs/data/checkpoints/sft10z-PushCube-v1-seed0  # committed (its README.md)
train: {total_env_steps: 100000, eval_every: 4, eval_episodes: 20, tensorboard: false, sigma: 0.2,
        ppo.actor_lr: 5.0e-6}
heldout: {episodes: 50, seed: 300000}
seeds: [0, 1, 2]
grid:
  method: [structrl]
  consistency: [last_last, 2ndlast_2ndlast, 2ndlast_last, random_last]
compare: [[structrl-consistency2ndlast_2ndlast, structrl-consistencylast_last],
          [structrl-consistency2ndlast_last, structrl-consistencylast_last],
          [structrl-consistencyrandom_last, structrl-consistencylast_last]]
