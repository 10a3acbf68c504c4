"""jcco_jax: exact joint communication-control strategy optimisation for multi-agent LQG."""
