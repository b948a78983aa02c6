"""The persistent compilation cache switch: config folder, environment override, off."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from jgrasp.runtime import compile_cache


@pytest.fixture
def restore_cache_config():
    before = (
        jax.config.jax_compilation_cache_dir,
        jax.config.jax_persistent_cache_min_compile_time_secs,
    )
    yield
    compile_cache.use(before[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])


def test_enable_uses_the_config_folder_and_stores_programs(
    tmp_path, monkeypatch, restore_cache_config
):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    jax.jit(lambda x: x + 1)(1.0)  # something compiled before: the switch must still take effect
    folder = tmp_path / "xla"
    assert compile_cache.enable(str(folder)) == str(folder)
    assert jax.config.jax_compilation_cache_dir == str(folder)
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs", 0.0
    )  # store even this tiny program
    jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)(jnp.arange(7.0)).block_until_ready()
    assert any(p.name.endswith("-cache") for p in folder.iterdir())


def test_environment_wins_and_empty_turns_it_off(tmp_path, monkeypatch, restore_cache_config):
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "env"))
    assert compile_cache.enable(str(tmp_path / "cfg")) == str(tmp_path / "env")
    assert not (tmp_path / "cfg").exists()
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    env = tmp_path / "env"
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # store even tiny programs
    jax.jit(lambda x: jnp.cos(x) * 5.0 - 2.0)(jnp.arange(5.0)).block_until_ready()
    stored = sorted(p.name for p in env.iterdir())
    assert any(name.endswith("-cache") for name in stored)  # on, from the call above
    assert compile_cache.enable("") is None
    jax.jit(lambda x: jnp.tanh(x) * 7.0 + 4.0)(jnp.arange(5.0)).block_until_ready()
    assert sorted(p.name for p in env.iterdir()) == stored  # off: the new program was not stored
    assert compile_cache.enable(None) is None
