# Does StructRL's lead over Gaussian survive without PPO's KL early stop? With target_kl 0.05 (the
# default: an update's epochs stop once the approx KL of a minibatch passes it) the five-way runs
# were cut short in 45-57 % of Gaussian's actor updates and 2-10 % of StructRL's (history.jsonl's
# early_stop): the KL of a mean shift along the chunk is smaller under AR(1) noise, so the same
# threshold lets StructRL take more of its epochs. These arms are the five-way's structrl and
# gaussian (experiments/pushcube-five-way.yaml: the same checkpoint, budget, lr, sigma, async
# collection, held-out seeds) with the early stop off; PPO's ratio clip stays. Run seed by seed;
# seeds 3-4 were added after 0-2 had run (the five-way's structrl and gaussian have five).
#   structrl sweep --spec experiments/pushcube-target-kl.yaml
name: pushcube-target-kl
checkpoint: docs/data/checkpoints/sft10z-PushCube-v1-seed0
train: {total_env_steps: 200000, eval_every: 5, eval_episodes: 20, tensorboard: false, ppo.actor_lr: 5.0e-6,
        ppo.target_kl: null}
heldout: {episodes: 50, seed: 300000}
arms:
  - {method: gaussian, sigma: 0.2, label: gaussian, seeds: [0, 1, 2, 3, 4]}
  - {method: structrl, sigma: 0.2, label: structrl, seeds: [0, 1, 2, 3, 4]}
compare:
  - [structrl, gaussian]
