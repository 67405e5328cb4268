"""TOML run configurations (installed as ``sqwarp.configs`` so that ``sqwarp demo`` finds its config)."""
