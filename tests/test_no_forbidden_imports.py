"""Our code is pure JAX: it never imports Flax, Optax, Equinox or Haiku (Brax may, for itself)."""
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
FORBIDDEN = re.compile(r"^\s*(import|from)\s+(flax|optax|equinox|haiku)\b", re.M)


def test_no_flax_optax_equinox_haiku():
    files = [p for pkg in ("atvla_jax", "envs_mjx", "train") for p in (ROOT / pkg).rglob("*.py")]
    assert files, "no source files found"
    hits = [str(p.relative_to(ROOT)) for p in files if FORBIDDEN.search(p.read_text())]
    assert not hits, f"forbidden imports in {hits}"
