"""Learners: an update step with its optimisers and resumable train state, as plain objects over
tensors (no IO, no Redis, no Ray). `ppo.PPOLearner` updates on rollout segments,
`awac.AWACLearner` on replay minibatches; the losses they minimise are in `structrl.algos`."""
