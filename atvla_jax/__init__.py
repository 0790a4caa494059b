"""AT-VLA in pure JAX: configs (`atvla_jax.config`) and the policy's pure functions (`atvla_jax.policy`)."""
from atvla_jax import config, policy
from atvla_jax.config import Config
from atvla_jax.slow_cache import SlowCache

__all__ = ["config", "policy", "Config", "SlowCache"]
