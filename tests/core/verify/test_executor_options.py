"""verify/executor_options.py: the --workers / --backend / --address options, their
merge over a config's settings, and the executor they make."""
from __future__ import annotations

import argparse

import pytest

from corwa_crown.verify.executor import ProcessExecutor
from corwa_crown.verify.executor_options import (ExecutorSettings, SettingsError, add_executor_arguments,
                                                 settings_from_args)


def _args(*argv):
    p = argparse.ArgumentParser()
    add_executor_arguments(p)
    return p.parse_args(list(argv))


def test_flags_left_out_keep_the_base_settings():
    base = ExecutorSettings("ray", 4, "10.0.0.1:6379")
    assert settings_from_args(_args(), base) == base
    assert settings_from_args(_args("--workers", "2"), base) == ExecutorSettings("ray", 2, "10.0.0.1:6379")
    assert settings_from_args(_args("--address", "auto"), base) == ExecutorSettings("ray", 4, "auto")
    # another backend drops the base's Ray address instead of failing on it
    assert settings_from_args(_args("--backend", "process"), base) == ExecutorSettings("process", 4, None)
    assert settings_from_args(_args()) == ExecutorSettings()


def test_bad_combinations_are_refused_with_a_message():
    with pytest.raises(SettingsError, match="--address needs --backend ray"):
        settings_from_args(_args("--address", "auto"))
    with pytest.raises(SettingsError, match="--address needs --backend ray"):
        settings_from_args(_args("--backend", "process", "--address", "auto"), ExecutorSettings("ray", 2))
    with pytest.raises(SettingsError, match="workers must be an integer >= 1"):
        ExecutorSettings("process", 0)
    with pytest.raises(SettingsError, match="backend must be one of"):
        ExecutorSettings("pool", 2)


@pytest.mark.parametrize("value", ["0", "-1", "x"])
def test_workers_flag_rejects_non_positive_integers(value, capsys):
    with pytest.raises(SystemExit) as e:
        _args("--workers", value)
    assert e.value.code == 2 and "--workers: expected an integer >= 1" in capsys.readouterr().err


def test_in_process_settings_make_no_executor():
    assert ExecutorSettings().make() is None and not ExecutorSettings().fans_out
    st = ExecutorSettings("process", 2)
    assert st.fans_out
    ex = st.make()
    try:
        assert isinstance(ex, ProcessExecutor) and ex.workers == 2
    finally:
        ex.close()
