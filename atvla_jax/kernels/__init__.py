"""Serving kernels of the action expert in Pallas (Triton on GPU, Pallas' interpreter elsewhere).

Nothing here is needed to read, train or run the model: `config.Compute(expert_dense="pallas")` and
`Compute(expert_attention="pallas")` select them, and only then are they imported (`dit_block.dense_ops`,
`attention.attend_tokens`, `action_expert`), so an import of the model never loads `jax.experimental.pallas`.

- `kernels.dense`: the DiT block's two dense sub-layer shapes, each one kernel;
- `kernels.attention`: grouped-query attention in one kernel with an online softmax.
"""
