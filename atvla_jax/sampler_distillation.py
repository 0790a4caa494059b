"""Few-step sampler distillation (beyond the paper; issue 16): a student action expert whose K Euler steps reproduce
the teacher's N-step flow sample from the same noise (output distillation, as Luhman & Luhman 2021 did for DDIM).

    L_d = mean over [B, H, A] of (x0_student - sg(x0_teacher))^2,
    x0_student = Euler_K(v_student; noise, cond, cache),  x0_teacher = Euler_N(v_teacher; noise, cond, cache).

Only the expert differs between the two: the SlowCache and the condition token come from the student's params,
whose slow stream and fast encoders are the teacher's (frozen: `train.distill` trains the expert alone), so both
samplers see exactly the serving inputs. Gradients flow through all K student steps (K is 1 or 2: cheap).
The student is served with `Compute(euler_steps=K)`; its checkpoint records that as its compute.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from atvla_jax import observations
from atvla_jax.config import COMPUTE, Compute, Config
from atvla_jax.fast_stream import fast_tokens, query_switch, sample_actions
from atvla_jax.slow_cache import cache_projection
from atvla_jax.slow_stream import slow_tokens


def distill_loss(params: dict, teacher_expert: dict, batch: dict, key, cfg: Config, *, student_steps: int,
                 teacher_steps: int = 0, compute: Compute = COMPUTE):
    """(scalar L_d, metrics) of the student `params` against `teacher_expert` (params["expert"] of the teacher) on a
    training batch's observations (docs/interfaces.md; its target chunks are not used: the teacher's sample is the
    target). `teacher_steps` 0 = the config's `flow_steps`. Errors are in normalized action units (action std)."""
    if student_steps < 1:
        raise ValueError(f"student_steps={student_steps}: expected >= 1")
    batch = observations.select_batch(batch, cfg)
    tokens, token_mask = slow_tokens(params["slow"], batch["slow"], cfg, compute=compute)
    cache = cache_projection(params["cache_projection"], tokens, token_mask)
    state_token, tactile_token, logit = fast_tokens(params, batch["fast"], cfg, compute=compute)
    cond, _ = query_switch(state_token, tactile_token, logit, cfg)  # the gate decides, as when serving
    noise = jax.random.normal(key, (cond.shape[0], cfg.chunk, cfg.action_dim), jnp.float32)  # [B, H, A]
    teacher = sample_actions({"expert": teacher_expert}, cond, cache, noise, cfg,
                             compute=dataclasses.replace(compute, euler_steps=teacher_steps))
    teacher = jax.lax.stop_gradient(teacher)
    student = sample_actions(params, cond, cache, noise, cfg,
                             compute=dataclasses.replace(compute, euler_steps=student_steps))
    err = student - teacher  # [B, H, A]
    loss = jnp.mean(jnp.square(err))
    return loss, {"distill_loss": loss, "distill_mean_abs": jnp.mean(jnp.abs(err)),
                  "distill_max_abs": jnp.max(jnp.abs(err)), "loss": loss}
