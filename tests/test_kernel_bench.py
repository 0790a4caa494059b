"""kernel_bench: every candidate tiling is legal and correct, and its profile name is the kernel's real name."""
import json

import jax
import jax.numpy as jnp
import pytest

from atvla_jax import config
from atvla_jax.bench import kernel_bench as kb


def test_candidates_follow_tritons_rules_and_cover_the_defaults():
    from atvla_jax.kernels.dense import check_block
    shapes = kb.block_shapes(config.get("go1"))
    assert [s.kind for s in shapes].count("attention") == 2 and len(shapes) == 7
    for shape in shapes:
        cands = kb.candidates(shape)
        assert cands, shape.name
        for c in cands:
            if shape.kind != "attention":
                check_block("block_n", c["block_n"], shape.n, "N")
                check_block("block_k", c["block_k"], shape.k, "K")
    fc2 = next(s for s in shapes if s.name == "mlp fc2")
    assert (fc2.k, fc2.n) == (4096, 1024) and {"block_n": 16, "block_k": 128} in kb.candidates(fc2)


def test_cpu_run_checks_every_tiling_against_jnp(tmp_path):
    out = tmp_path / "kb.json"
    kb.main(["--config", "sim_small", "--device", "cpu", "--dtype", "f32", "--calls", "1", "--max-candidates", "1",
             "--json", str(out)])
    result = json.loads(out.read_text())
    assert result["timing"] == "wall" and len(result["shapes"]) == 7
    for entry in result["shapes"]:
        assert [r["impl"] for r in entry["rows"]] == ["jnp", "pallas"], entry["name"]
        for r in entry["rows"]:
            assert "error" not in r and r["max_abs_err"] < 1e-4 and r["us"] > 0 and r["gb_per_s"] > 0, r


@pytest.mark.parametrize("name", ["self q/k/v", "mlp fc1 + gelu", "mlp fc2", "cross attention"])
def test_profile_name_is_the_lowered_kernels_name(monkeypatch, name):
    """On GPU the bench finds each tiling's device time by kernel name: the name it looks for must be the
    one the kernel lowers with (cross-platform lowering for cuda, on CPU)."""
    from jax import export

    from atvla_jax.kernels import attention as fa
    from atvla_jax.kernels import dense as fd
    monkeypatch.setattr(fd, "interpret_mode", lambda: False)
    monkeypatch.setattr(fa, "interpret_mode", lambda: False)
    shape = next(s for s in kb.block_shapes(config.get("go1")) if s.name == name)
    blocks = kb.candidates(shape)[-1]
    args = {k: jax.ShapeDtypeStruct(v.shape, jnp.bfloat16 if v.dtype.kind == "f" else v.dtype)
            for k, v in kb.make_inputs(shape, jnp.bfloat16).items()}
    triton = "__gpu$xla.gpu.triton"
    text = export.export(jax.jit(kb.kernel_fn(shape, blocks)), platforms=["cuda"],
                         disabled_checks=[export.DisabledSafetyCheck.custom_call(triton)])(args).mlir_module()
    assert kb.profile_name(shape, blocks) in text
