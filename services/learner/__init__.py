"""Learner processes: the PPO and AWAC services (Redis in, weights out) around the library's
update steps (`structrl.learners`), on one scaffold (`services.learner.scaffold`)."""
