"""`python -m atvla_jax.serve_bench`: an alias of `atvla_jax.bench.serve_bench` (same flags, same output)."""
from atvla_jax.bench.serve_bench import main, parse_args, run  # noqa: F401

if __name__ == "__main__":
    main()
