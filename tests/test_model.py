"""The model's promises (paper Sec. 3.2-3.4), on random params and fresh random inputs, tiny configs."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atvla_jax import config, policy
from atvla_jax.action_expert import action_expert, layer_caches, time_conditioning
from atvla_jax.config import TACTILE_FORMATS, VARIANTS, Compute
from atvla_jax.fast_stream import fast_tokens, query_switch
from atvla_jax.observations import ObservationError

# adaLN-Zero would make a freshly initialised expert ignore its condition token; the promises below are
# about the wiring, so they are checked on a random (non-zero) net.
TINY = config.get("sim_small", slow_layers=1, expert_layers=2, chunk=8, adaln_zero=False)


def make_obs(seed, cfg, batch=3):
    rng = np.random.default_rng(seed)
    instruction = rng.integers(1, cfg.vocab_size, (batch, cfg.max_text_tokens)).astype(np.int32)
    instruction[:, -4:] = 0  # padding
    s = cfg.image_size
    draw = {"force6d": lambda shape: rng.standard_normal(shape) * 5, "marker2d": rng.standard_normal,
            "vt_image": rng.random}
    return {
        "images": rng.random((batch, cfg.n_cameras, s, s, 3), np.float32),
        "instruction": instruction,
        "state": rng.standard_normal((batch, cfg.state_dim)).astype(np.float32),
        "tactile": {fmt: draw[fmt]((batch, *cfg.tactile_shape(fmt))).astype(np.float32) for fmt in TACTILE_FORMATS},
    }


def with_gate_bias(params, bias):
    """The same params with the gate's output bias replaced (forces the gate on/off or splits a batch)."""
    gate = dict(params["tactile_gate"], fc2={"w": params["tactile_gate"]["fc2"]["w"], "b": jnp.full((1,), bias)})
    return dict(params, tactile_gate=gate)


@pytest.fixture(scope="module")
def gated():
    cfg = dataclasses.replace(TINY, variant="Ex3")
    return cfg, policy.init(jax.random.key(0), cfg)


def test_inactive_gate_gives_vanilla_actions_and_active_gate_gives_tactile_query_actions(gated):
    cfg, params = gated
    obs = make_obs(1, cfg, batch=6)
    key = jax.random.key(2)
    # put the threshold in the middle of this batch's logits so that some samples are in contact, some not
    _, _, logit = jax.jit(fast_tokens, static_argnums=2)(params, policy.observations.select_fast(obs, cfg), cfg)
    logit = np.asarray(logit - params["tactile_gate"]["fc2"]["b"])
    params = with_gate_bias(params, -float(np.median(logit)))
    cache = policy.slow_stream(params, obs, cfg)
    actions, prob = policy.fast_stream(params, cache, obs, key, cfg)
    active = np.asarray(prob) > 0.5
    assert 0 < active.sum() < len(active)

    vanilla, _ = policy.fast_stream(params, cache, obs, key, dataclasses.replace(cfg, variant="Ex0"))
    direct, _ = policy.fast_stream(params, cache, obs, key, dataclasses.replace(cfg, variant="Ex1"))
    assert np.max(np.abs(np.asarray(actions - vanilla)[~active])) <= 1e-6
    assert np.max(np.abs(np.asarray(actions - direct)[active])) <= 1e-6
    assert np.max(np.abs(np.asarray(vanilla - direct)[active])) > 1e-3  # the switch really changes something


def test_query_switch_selects_tactile_token_when_active_and_state_token_otherwise(gated):
    cfg, params = gated
    obs = policy.observations.select_fast(make_obs(3, cfg, batch=4), cfg)
    state_token, tactile_token, logit = jax.jit(fast_tokens, static_argnums=2)(params, obs, cfg)
    active = jnp.array([True, False, True, False])
    cond, prob = query_switch(state_token, tactile_token, logit, cfg, active=active)
    np.testing.assert_array_equal(cond[active], tactile_token[active])
    np.testing.assert_array_equal(cond[~active], state_token[~active])
    np.testing.assert_allclose(prob, jax.nn.sigmoid(logit), rtol=1e-6)
    kept = dataclasses.replace(cfg, keep_state_in_contact=True)
    cond, _ = query_switch(state_token, tactile_token, logit, kept, active=active)
    np.testing.assert_allclose(cond[active], (tactile_token + state_token)[active], rtol=1e-6)


@pytest.mark.parametrize("bias, depends", [(30.0, True), (-30.0, False)])
def test_actions_depend_on_touch_only_when_the_gate_is_active(gated, bias, depends):
    cfg, params = gated
    params = with_gate_bias(params, bias)
    obs, other = make_obs(4, cfg), make_obs(5, cfg)
    touched = dict(obs, tactile=other["tactile"])  # same vision, language and state; different touch
    key = jax.random.key(6)
    cache = policy.slow_stream(params, obs, cfg)
    a, prob = policy.fast_stream(params, cache, obs, key, cfg)
    b, _ = policy.fast_stream(params, cache, touched, key, cfg)
    assert bool(np.all((np.asarray(prob) > 0.5) == depends))
    if depends:
        assert float(jnp.max(jnp.abs(a - b))) > 1e-3
    else:
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("variant", ["Ex3", "Ex7"])  # force6d and vt_image; Ex0/Ex1 fast paths are checked above
def test_fast_stream_on_cached_slow_stream_equals_the_one_program_policy(variant):
    cfg = dataclasses.replace(TINY, variant=variant)
    params = policy.init(jax.random.key(7), cfg)
    obs, key = make_obs(8, cfg), jax.random.key(9)
    cache = policy.slow_stream(params, obs, cfg)
    a, p = policy.fast_stream(params, cache, obs, key, cfg)
    b, q = policy.policy_apply(params, obs, key, cfg)
    assert float(jnp.max(jnp.abs(a - b))) <= 1e-5
    np.testing.assert_allclose(p, q, atol=1e-6)
    # shapes of the contract
    t = cfg.n_image_tokens + cfg.max_text_tokens
    assert cache.keys.shape == cache.values.shape == (cfg.expert_layers, 3, t, cfg.expert_kv_heads, cfg.expert_head_dim)
    assert cache.mask.shape == (3, t) and not bool(cache.mask[:, -1].any()) and bool(cache.mask[:, 0].all())
    assert a.shape == (3, cfg.chunk, 14) and a.dtype == jnp.float32 and p.shape == (3,)
    assert bool(jnp.all(jnp.isfinite(a)))
    expected_prob = {"none": 0.0, "direct": 1.0}.get(cfg.tactile_mode)
    if expected_prob is not None:
        np.testing.assert_array_equal(p, expected_prob)
    else:
        assert bool(jnp.all((p > 0) & (p < 1)))


def test_fast_stream_does_not_recompile_for_new_values(gated):
    cfg, params = gated
    cache = policy.slow_stream(params, make_obs(10, cfg), cfg)
    policy.fast_stream(params, cache, make_obs(11, cfg), jax.random.key(0), cfg)
    fast_n, slow_n = policy.fast_stream_jit._cache_size(), policy.slow_stream_jit._cache_size()
    outs = []
    for seed in range(12, 15):
        obs = make_obs(seed, cfg)
        cache = policy.slow_stream(params, obs, cfg)
        outs.append(policy.fast_stream(params, cache, obs, jax.random.key(seed), cfg)[0])
    assert policy.fast_stream_jit._cache_size() == fast_n
    assert policy.slow_stream_jit._cache_size() == slow_n
    assert float(jnp.max(jnp.abs(outs[0] - outs[1]))) > 0  # new values really went in


@pytest.mark.parametrize("path, bad, message", [
    (("state",), np.zeros((3, 13), np.float32), "obs['state']: expected shape [B, 14]"),
    (("tactile", "force6d"), np.zeros((3, 4, 5), np.float32), "obs['tactile']['force6d']"),
    (("images",), np.zeros((3, 2, 32, 32, 3), np.float32), "obs['images']"),
    (("instruction",), np.zeros((3, 16), np.float32), "obs['instruction']: expected an integer dtype"),
    (("instruction",), np.zeros((3, 40), np.int32), "obs['instruction']: length 40 > max_text_tokens"),
    (("state",), np.zeros((2, 14), np.float32), "obs['state']: batch size 2 != 3"),
])
def test_wrong_shapes_name_the_field(gated, path, bad, message):
    cfg, params = gated
    obs = make_obs(16, cfg)
    node = obs
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = bad
    with pytest.raises(ObservationError, match=message.replace("[", r"\[").replace("]", r"\]")):
        policy.policy_apply(params, obs, jax.random.key(0), cfg)


def test_missing_fields_name_the_field(gated):
    cfg, params = gated
    obs = make_obs(17, cfg)
    del obs["tactile"]["force6d"]
    with pytest.raises(ObservationError, match=r"missing field obs\['tactile'\]\['force6d'\]"):
        policy.policy_apply(params, obs, jax.random.key(0), cfg)
    obs = make_obs(17, cfg)
    batch = {"slow": obs, "fast": obs, "actions": np.zeros((3, cfg.chunk, 14), np.float32),
             "action_mask": np.ones((3, cfg.chunk), np.float32)}
    with pytest.raises(ObservationError, match=r"missing field batch\['contact'\]"):
        policy.loss(params, batch, jax.random.key(0), cfg)
    batch["contact"] = np.zeros((3,), np.float32)
    batch["actions"] = np.zeros((3, cfg.chunk + 1, 14), np.float32)
    with pytest.raises(ObservationError, match=r"batch\['actions'\]: expected shape \[B, 8, 14\]"):
        policy.loss(params, batch, jax.random.key(0), cfg)
    # a variant without touch needs no tactile field at all
    del obs["tactile"]
    policy.policy_apply(params, obs, jax.random.key(0), dataclasses.replace(cfg, variant="Ex0"))


def test_cross_attention_maps_are_distributions_over_valid_slow_tokens(gated):
    cfg, params = gated
    obs = make_obs(18, cfg)
    maps = policy.cross_attention_maps(params, obs, jax.random.key(3), cfg)
    w = maps["weights"]
    assert w.shape == (cfg.expert_layers, 3, cfg.expert_heads, 1 + cfg.chunk, cfg.n_slow_tokens)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-5)
    assert float(w[..., -4:].max()) == 0.0  # padding text tokens get no attention
    a, _ = policy.policy_apply(params, obs, jax.random.key(3), cfg)
    np.testing.assert_allclose(maps["actions"], a, atol=1e-5)
    heat = policy.image_attention(w, cfg)
    assert heat.shape == (3, cfg.n_cameras, cfg.image_size // cfg.patch_size, cfg.image_size // cfg.patch_size)


def test_variants_follow_paper_table_3():
    assert VARIANTS["Ex0"].tactile_mode == "none"
    assert [config.get("sim_small", variant=v).tactile_format for v in ("Ex1", "Ex4", "Ex6")] == list(
        config.TACTILE_FORMATS)
    assert [config.get("sim_small", variant=v).tactile_format for v in ("Ex3", "Ex5", "Ex7")] == list(
        config.TACTILE_FORMATS)
    assert {v for v in VARIANTS if config.get("sim", variant=v).dual_stream} == {"Ex3", "Ex5", "Ex7"}
    assert {v for v in VARIANTS if config.get("sim", variant=v).uses_gate} == {"Ex2", "Ex3", "Ex5", "Ex7"}
    assert {v for v in VARIANTS if config.get("sim", variant=v).tactile_mode == "direct"} == {"Ex1", "Ex4", "Ex6"}
    with pytest.raises(ValueError, match="variant='Ex9'"):
        config.get("sim_small", variant="Ex9")
    with pytest.raises(ValueError, match="config 'huge'"):
        config.get("huge")


def test_go1_is_go1_sized():
    cfg = config.get("go1")
    shapes = jax.eval_shape(lambda key: policy.init(key, cfg), jax.random.key(0))
    counts = policy.param_counts(shapes)
    assert 1.8e9 < counts["slow_stream"] < 2.4e9
    assert 0.25e9 < counts["vision"] < 0.35e9
    assert 0.25e9 < counts["action_expert"] < 0.4e9
    assert cfg.tokens_per_camera == 256 and cfg.chunk == 30 and cfg.flow_steps == 5


def test_bf16_serving_matches_f32_roughly(gated):
    cfg, params = gated
    obs, key = make_obs(19, cfg), jax.random.key(4)
    a32, _ = policy.policy_apply(params, obs, key, cfg)
    a16, _ = policy.policy_apply(policy.cast_params(params, jnp.bfloat16), obs, key, cfg,
                                 compute=Compute(dtype="bfloat16"))
    assert a16.dtype == jnp.float32
    err = float(jnp.mean(jnp.abs(a16 - a32))) / float(jnp.mean(jnp.abs(a32)))
    assert err < 0.1


def test_dot_product_attention_gives_the_same_actions_as_ours(gated):
    """expert_attention="dot_product" (jax.nn.dot_product_attention, the call "cudnn" makes on GPU) == "einsum"."""
    cfg, params = gated
    obs, key = make_obs(21, cfg), jax.random.key(22)
    cache = policy.slow_stream(params, obs, cfg)
    a, p = policy.fast_stream(params, cache, obs, key, cfg)
    b, q = policy.fast_stream(params, cache, obs, key, cfg, compute=Compute(expert_attention="dot_product"))
    assert float(jnp.max(jnp.abs(a - b))) <= 1e-5
    np.testing.assert_array_equal(p, q)
    with pytest.raises(ValueError, match="expert_attention"):
        Compute(expert_attention="flash")


def test_slow_attention_dot_product_gives_the_same_slow_cache():
    """slow_attention="dot_product" (jax.nn.dot_product_attention, the call "cudnn" makes on GPU) == "einsum", in the
    vision tower (no mask) and the backbone (padded text masked)."""
    cfg = dataclasses.replace(TINY, variant="Ex3", vit_layers=1, vit_width=32, vit_heads=2)
    params = policy.init(jax.random.key(3), cfg)
    obs = make_obs(23, cfg)
    a = policy.slow_stream(params, obs, cfg)
    b = policy.slow_stream(params, obs, cfg, compute=Compute(slow_attention="dot_product"))
    for x, y in ((a.keys, b.keys), (a.values, b.values)):
        assert float(jnp.max(jnp.abs(x - y))) <= 1e-5 * max(1.0, float(jnp.max(jnp.abs(x))))
    np.testing.assert_array_equal(a.mask, b.mask)
    with pytest.raises(ValueError, match="slow_attention"):
        Compute(slow_attention="pallas")


@pytest.mark.parametrize("dense,attention", [("pallas", "einsum"), ("pallas", "dot_product"), ("pallas", "pallas"),
                                             ("jnp", "pallas")])
def test_pallas_kernels_give_the_same_actions(gated, dense, attention):
    """The Pallas kernels (`kernels.dense`, `kernels.attention`; Pallas' interpreter on CPU; tokens padded to a
    power of 2, the cache's keys to the kernel's blocks, the pads masked) == the jnp expert."""
    cfg, params = gated
    obs, key = make_obs(23, cfg), jax.random.key(24)
    cache = policy.slow_stream(params, obs, cfg)
    a, p = policy.fast_stream(params, cache, obs, key, cfg)
    b, q = policy.fast_stream(params, cache, obs, key, cfg, compute=Compute(expert_dense=dense,
                                                                             expert_attention=attention))
    assert a.shape == b.shape
    assert float(jnp.max(jnp.abs(a - b))) <= 1e-4 * max(1.0, float(jnp.max(jnp.abs(a))))
    np.testing.assert_array_equal(p, q)


def test_pallas_expert_dense_refuses_per_sample_flow_times(gated):
    """Training's per-sample flow times need the jnp expert: a clear error, not a wrong broadcast."""
    cfg, params = gated
    pallas = Compute(expert_dense="pallas")
    obs = make_obs(25, cfg)
    cache = policy.slow_stream(params, obs, cfg)
    block_mod, final_mod = time_conditioning(params["expert"], jnp.array([0.1, 0.5, 0.9]), cfg)
    x_t = jnp.zeros((3, cfg.chunk, cfg.action_dim))
    cond = jnp.zeros((3, cfg.expert_width))
    with pytest.raises(ValueError, match="one flow time"):
        action_expert(params["expert"], cond, x_t, block_mod, final_mod, layer_caches(cache, pallas), cache.mask, cfg,
                      compute=pallas)
    with pytest.raises(ValueError, match="expert_dense"):
        Compute(expert_dense="triton")


def test_compute_options_are_not_the_model_config():
    """How the model runs is `Compute`, never a field of the model config a checkpoint must match; the names
    they had inside it (a checkpoint from before) map onto `Compute`, "xla" to what it meant in each."""
    with pytest.raises(ValueError, match="how the model is computed"):
        config.get("sim_small", dtype="bfloat16")
    fields = {f.name for f in dataclasses.fields(config.Config)}
    assert not fields & ({f.name for f in dataclasses.fields(Compute)} | set(config.LEGACY_COMPUTE))
    old = {**dataclasses.asdict(TINY), "dtype": "bfloat16", "unroll_steps": True, "attention_impl": "xla",
           "expert_kernels": "xla"}
    model, compute = config.split_legacy(old)
    assert config.Config(**model) == TINY
    assert compute == Compute(dtype="bfloat16", unroll_steps=True, expert_attention="dot_product", expert_dense="jnp")
