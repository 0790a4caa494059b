"""Shared test fixtures (not a test module): a tiny model config for the train tests, which compiles in seconds
on 2 CPU cores. Tests import it as `from tiny import TINY` (tests/ is on sys.path)."""
TINY = dict(image_size=16, patch_size=8, slow_layers=1, slow_width=32, slow_heads=2, slow_kv_heads=2,
            slow_head_dim=16, expert_layers=1, expert_width=32, expert_heads=2, expert_kv_heads=1,
            expert_head_dim=16, time_embed_dim=16, tactile_hidden=32, gate_hidden=16, chunk=4, adaln_zero=False)
