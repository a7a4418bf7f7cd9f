import flash_attn_not_installed  # noqa: F401  (stands for the heavy optional imports)

Trainer = None
