# Controller-unit actions (the checkpoint was trained with --action-norm none); superseded by
# experiments/pushcube-five-way.yaml, which starts from the z-scored checkpoint. One run finished.
# The paper's ablation b on PushCube-v1 from the 10-demo SFT checkpoint: where the exploration noise
# goes (action space against in the chain) and whether it is structured, each method at its setting
# from experiments/pushcube-tuning.yaml (gaussian: sigma 0.1; structrl and structrl_rho_low: sigma
# 0.05; all at actor lr 5e-6, the lr both tuned methods chose; the in-chain methods use their own
# noise scales and were not tuned separately), the same 300k-env-step budget for every run, 5 seeds
# for the two tuned methods and 3 for the others. Held-out success on 50 episodes from seed 300000.
#   structrl sweep --spec experiments/pushcube-five-way-controller-units.yaml
name: pushcube-five-way-controller-units
checkpoint: docs/data/checkpoints/sft10-PushCube-v1-seed0  # committed (its README.md)
train: {total_env_steps: 300000, eval_every: 6, eval_episodes: 20, tensorboard: false, ppo.actor_lr: 5.0e-6}
heldout: {episodes: 50, seed: 300000}
arms:
  - {method: gaussian, sigma: 0.1, label: gaussian, seeds: [0, 1, 2, 3, 4]}
  - {method: structrl, sigma: 0.05, label: structrl, seeds: [0, 1, 2, 3, 4]}
  - {method: structrl_rho_low, sigma: 0.05, label: structrl_rho_low, seeds: [0, 1, 2]}
  - {method: flow_sde, label: flow_sde, seeds: [0, 1, 2]}
  - {method: flow_sde_structured, label: flow_sde_structured, seeds: [0, 1, 2]}
  - {method: flow_noise, label: flow_noise, seeds: [0, 1, 2]}
