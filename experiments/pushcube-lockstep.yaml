# Lock-step collection (`structrl train --collection lockstep`, docs/ARCHITECTURE.md): two runs of
# one configuration and seed, which must make the same updates and end with the same weights and
# held-out episodes, and their wall time against the asynchronous run of the same configuration
# and seed (experiments/pushcube-denoise-steps.yaml, T = 4, seed 1) on the same machine.
#   structrl sweep --spec experiments/pushcube-lockstep.yaml
name: pushcube-lockstep
checkpoint: docs/data/checkpoints/sft10z-PushCube-v1-seed0  # committed (its README.md)
train: {total_env_steps: 100000, eval_every: 4, eval_episodes: 20, tensorboard: false, sigma: 0.2,
        ppo.actor_lr: 5.0e-6, collection: lockstep}
heldout: {episodes: 50, seed: 300000}
seeds: [1]
arms:
  - {method: structrl, label: structrl-lockstep-a}
  - {method: structrl, label: structrl-lockstep-b}
compare: [[structrl-lockstep-a, structrl-lockstep-b]]
