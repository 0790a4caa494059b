"""The shape of the code: the model (`atvla_jax`) and the simulator (`envs_mjx`) never import each other or
`train`; nothing of ours imports Flax, Optax, Equinox or Haiku (Brax may, for itself); importing the model
loads neither the serving kernels nor the benchmarks; the robot's layout is one table both sides agree on."""
import ast
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("atvla_jax", "envs_mjx", "train")
FORBIDDEN = {  # package -> top-level modules it must never import, at module level or inside a function
    "atvla_jax": {"envs_mjx", "train"},
    "envs_mjx": {"atvla_jax", "train"},
    "train": set(),
}
NO_ONE = {"flax", "optax", "equinox", "haiku"}


def imported_modules(path: pathlib.Path) -> set[str]:
    """Every module an `import` or `from ... import` of `path` names (absolute imports; relative ones are ours)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_the_model_and_the_simulator_import_neither_each_other_nor_train_nor_flax_optax_equinox_haiku():
    hits = []
    for package in PACKAGES:
        files = sorted((ROOT / package).rglob("*.py"))
        assert files, f"no source files in {package}"
        for path in files:
            for module in imported_modules(path):
                top = module.split(".")[0]
                if top in FORBIDDEN[package] | NO_ONE:
                    hits.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not hits, "\n".join(hits)


def test_importing_the_model_loads_no_serving_kernel_and_no_benchmark():
    """The Pallas kernels are imported where a `Compute` selects them, the benchmarks by their CLIs."""
    code = ("import sys; import atvla_jax, atvla_jax.policy, atvla_jax.serve; "
            "print(sorted(m for m in sys.modules if m.startswith(('atvla_jax.kernels', 'atvla_jax.bench', "
            "'jax.experimental.pallas', 'envs_mjx', 'train'))))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]", out.stdout


def test_the_robot_layout_has_one_source_that_the_model_agrees_with():
    from atvla_jax import config
    from envs_mjx import env as env_lib
    from train import action_space, dataset

    cfg = config.get("sim_small")
    assert cfg.action_dim == cfg.state_dim == env_lib.ACTION_DIM == len(env_lib.ARMS) * len(env_lib.ARM_AXES)
    assert config.GRIP_DIMS == env_lib.GRIP_DIMS == action_space.GRIP_DIMS  # proprio="grip" reads the grip dims
    assert dataset.TACTILE_FORMATS is config.TACTILE_FORMATS
    assert cfg.tactile_shape("force6d")[0] == env_lib.N_PADS


def test_every_command_of_pyproject_is_a_main_function():
    import importlib
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"atvla-train", "atvla-serve", "atvla-serve-bench", "envs-mjx-generate"} <= set(scripts)
    for name, target in scripts.items():
        module, function = target.split(":")
        assert function == "main" and callable(getattr(importlib.import_module(module), function)), name
