"""AT-VLA in pure JAX: what the model is and how it runs (`atvla_jax.config`), and the policy's pure functions
(`atvla_jax.policy`). docs/map.md maps the paper's concepts to the files of this package."""
from atvla_jax import config, policy
from atvla_jax.config import Compute, Config
from atvla_jax.slow_cache import SlowCache

__all__ = ["config", "policy", "Compute", "Config", "SlowCache"]
