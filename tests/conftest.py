import os
import sys

import jax

# Persistent compilation cache: repeated test runs skip most XLA compilation.
jax.config.update(
    "jax_compilation_cache_dir",
    os.environ.get(
        "JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".cache", "jax")
    ),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# Make the independent references in tests/reference importable.
sys.path.insert(0, os.path.dirname(__file__))
