"""The search options shared by ``corwa verify`` and ``corwa batch`` reach the verifier."""
import pytest

from corwa_crown.cli import build_parser


def _args(cmd, *extra):
    base = ["verify", "a.onnx", "b.vnnlib"] if cmd == "verify" else ["batch", "i.csv"]
    return build_parser(only=cmd).parse_args(base + list(extra))


def test_verify_config_takes_probe_samples_and_alpha_options():
    from corwa_crown.commands.verify_cmd import CLI_PROBE_SAMPLES, config_from_args
    cfg = config_from_args(_args("verify"))
    assert cfg.probe_samples == CLI_PROBE_SAMPLES and cfg.bab.alpha_depth is None
    cfg = config_from_args(_args("verify", "--probe-samples", "99", "--alpha-depth", "7",
                                 "--alpha-iters", "3", "--alpha-gap", "0.5", "--max-boxes", "1000"))
    assert (cfg.probe_samples, cfg.bab.alpha_depth, cfg.bab.alpha_iters, cfg.bab.alpha_gap,
            cfg.bab.max_boxes) == (99, 7, 3, 0.5, 1000)


def test_batch_workers_get_the_same_options():
    """batch once built its BabConfig from a fixed list and dropped the alpha options."""
    from corwa_crown.commands.verify_cmd import bab_options
    from corwa_crown.verify import batch
    args = _args("batch", "--probe-samples", "123", "--alpha-depth", "5", "--branching", "widest")
    saved = batch._VERIFIER
    try:
        batch._worker_init(1, bab_options(args), {"probe_samples": args.probe_samples})
        cfg = batch._VERIFIER.config
    finally:
        batch._VERIFIER = saved
    assert cfg.probe_samples == 123 and cfg.bab.alpha_depth == 5 and cfg.bab.branching == "widest"


@pytest.mark.parametrize("cmd", ["verify", "batch"])
@pytest.mark.parametrize("opt", ["--probe-samples", "--batch-size", "--max-boxes", "--alpha-iters"])
def test_non_positive_counts_are_usage_errors(cmd, opt, capsys):
    with pytest.raises(SystemExit) as e:
        _args(cmd, opt, "0")
    assert e.value.code == 2
    assert f"argument {opt}: expected an integer >= 1, got 0" in capsys.readouterr().err
