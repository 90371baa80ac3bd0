import argparse
import re

import pytest

from vogs_cp.agents.config import (
    SETTINGS,
    SETTINGS_BY_FIELD,
    ConfigError,
    RunConfig,
    add_run_arguments,
    broker_argv,
    config_from_args,
    config_to_argv,
    parse_bytes,
    read_setting,
)


def parse(argv):
    parser = argparse.ArgumentParser()
    add_run_arguments(parser)
    return config_from_args(parser.parse_args(argv))


@pytest.mark.parametrize(
    ("text", "expected"),
    [("300KB", 300_000), ("20KiB", 20_480), ("1MB", 1_000_000), ("1.5MB", 1_500_000), ("512", 512),
     ("2MiB", 2 * 1024**2), ("20kb", 20_000), ("7B", 7)],
)
def test_parse_bytes(text, expected):
    assert parse_bytes(text) == expected


@pytest.mark.parametrize("text", ["", "KB", "12XB", "-5", "1e3KB", "20 K B"])
def test_parse_bytes_rejects_garbage_naming_the_flag(text):
    with pytest.raises(ConfigError, match="--budget"):
        parse_bytes(text)


def test_flags_fill_the_config():
    config = parse(["--budget", "20KB", "--pose-noise", "0.2,0.5", "--latency-compensation", "--no-sign",
                    "--frames", "5", "--channel", "dsrc", "--ego", "all"])
    assert config.budget == 20_000
    assert config.pose_noise == (0.2, 0.5)
    assert config.latency_compensation and not config.sign
    assert (config.frames, config.channel, config.ego) == (5, "dsrc", "all")
    # the selection policy a budgeted run uses unless told: the one the budget sweeps keep the most with
    assert config.selection == "lacks-rare-size" and parse(["--selection", "lacks"]).selection == "lacks"


@pytest.mark.parametrize(
    ("argv", "message"),
    [(["--frames", "x"], "--frames"), (["--frames", "0"], "--frames"), (["--fusion", "magic"], "--fusion"),
     (["--clock", "fast"], "--clock"), (["--pose-noise", "a,b"], "--pose-noise"), (["--loss", "2"], "--loss"),
     (["--speed", "0"], "--speed"), (["--budget", "lots"], "--budget")],
)
def test_bad_flag_values_name_the_flag(argv, message):
    with pytest.raises(ConfigError, match=message):
        parse(argv)


def test_precision_is_compacts_and_travels_in_the_argv():
    config = parse(["--codec", "compact", "--precision", "coarse"])
    assert config.precision == "coarse"
    argv = config_to_argv(config)
    assert argv[argv.index("--precision") + 1] == "coarse" and parse(argv) == config
    with pytest.raises(ConfigError, match="--precision coarse .*--codec f32"):
        parse(["--precision", "coarse"])
    with pytest.raises(ConfigError, match="--precision: 'fine' is not one of full, coarse"):
        parse(["--codec", "compact", "--precision", "fine"])


def test_run_file_then_flags_override(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('[run]\nframes = 7\nbudget = "300KB"\nchannel = "cv2x"\nshared_medium = true\n')
    config = parse(["--config", str(path), "--frames", "3"])
    assert (config.frames, config.budget, config.channel, config.shared_medium) == (3, 300_000, "cv2x", True)


def test_run_file_errors_name_the_file_and_setting(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("frames = [\n")
    with pytest.raises(ConfigError, match="bad.toml.*not valid TOML"):
        parse(["--config", str(bad)])
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("colour = 'blue'\n")
    with pytest.raises(ConfigError, match="unknown setting 'colour'"):
        parse(["--config", str(unknown)])
    with pytest.raises(ConfigError, match="does not exist"):
        parse(["--config", str(tmp_path / "missing.toml")])


def test_argv_round_trip():
    config = RunConfig(frames=5, budget=20_000, pose_noise=(0.2, 0.2), latency_compensation=True, sign=False,
                       channel="dsrc", loss=0.1, connect=("tcp/127.0.0.1:7447",), seed=3)
    assert parse(config_to_argv(config)) == config
    assert config_to_argv(RunConfig()) == []


def test_deadlines_and_start_settings_are_flags_and_run_file_keys(tmp_path):
    path = tmp_path / "live.toml"
    path.write_text('[run]\nclock = "realtime"\ndeadline_ms = 150.0\nstart_grace_s = 2.5\nstart_timeout_s = 60\n'
                    'fallback = "none"\n')
    config = parse(["--config", str(path), "--start-timeout", "90"])
    assert (config.deadline_ms, config.start_grace_s, config.start_timeout_s) == (150.0, 2.5, 90.0)
    assert config.fallback == "none" and parse(["--fallback", "fast"]).fallback == "fast"
    assert parse([]).fallback == "auto"
    assert parse(config_to_argv(config)) == config  # they travel to the agents
    for argv, flag in ((["--start-grace", "-1"], "--start-grace"), (["--start-timeout", "0"], "--start-timeout"),
                       (["--deadline", "0"], "--deadline")):
        with pytest.raises(ConfigError, match=flag):
            parse(argv)


def test_every_setting_is_checked_once_where_the_config_is_built():
    """Values `vogs-cp run` used to pass to fail later inside the broker: refused at once, naming the flag."""
    for kwargs, message in (({"latency_ms": -5.0}, "--latency must not be negative (ms), got -5.0"),
                            ({"jitter_ms": -1.0}, "--jitter must not be negative (ms)"),
                            ({"rate_bps": 0.0}, "--rate must be positive (bit/s), got 0.0"),
                            ({"queue_age_ms": 0.0}, "--queue-age must be positive (ms)"),
                            ({"comm_range_m": float("nan")}, "--comm-range must be a finite number")):
        with pytest.raises(ConfigError, match=re.escape(message)):
            RunConfig(**kwargs)


def test_rates_read_with_units_as_the_sweep_reads_them():
    from vogs_cp.agents.config import read_setting

    assert [read_setting("rate_bps", t) for t in ("6000000", "6e6", "6M", "27Mbps", "500k")] == \
        [6e6, 6e6, 6e6, 27e6, 5e5]
    with pytest.raises(ConfigError, match=re.escape("--rate: 'fast' is not a rate")):
        read_setting("rate_bps", "fast")


def test_a_run_folder_is_known_by_its_marker_not_by_a_file_name(tmp_path):
    from vogs_cp.agents.config import check_out_folder, is_run_folder

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "run.json").write_text('{"my": "own notes"}')  # a user's own run.json is not a run's marker
    assert not is_run_folder(mine)
    with pytest.raises(ConfigError, match="holds no previous run"):
        check_out_folder(mine)
    failed = tmp_path / "failed"  # a run that failed while starting leaves only its summary.json
    (failed / "logs").mkdir(parents=True)
    (failed / "summary.json").write_text('{"run_id": "r0123456789", "complete": false}')
    assert is_run_folder(failed) and check_out_folder(failed) == failed


def test_the_broker_reads_every_shared_setting_with_the_runs_own_row():
    """broker/cli.py declares no setting of its own grammar: each flag it shares with `vogs-cp run` is read by
    the very row of the run's SETTINGS, so `--rate 6M` reads there as here and `--latency -5` is refused there
    with the run's words."""
    from vogs_cp.broker import cli as broker_cli

    parser = argparse.ArgumentParser(exit_on_error=False)
    broker_cli.add_arguments(parser)
    by_flag = {flag: action for action in parser._actions for flag in action.option_strings}
    shared = [s for s in SETTINGS if s.to_broker and s.field != "zenoh_config"]
    for s in shared:
        assert getattr(by_flag[s.flag].type, "setting", None) is SETTINGS_BY_FIELD[s.field], s.flag
        assert by_flag[s.flag].default == getattr(RunConfig(), s.field), s.flag  # the run's defaults
    for action in parser._actions:  # a float or int flag outside the table would be a second grammar
        assert action.type not in (float, int) or action.dest in ("secrets_fd",), action.option_strings
    assert parser.parse_args(["--run", "r", "--rate", "6M"]).rate_bps == 6e6
    for flag, bad in (("--latency", "-5"), ("--loss", "1.5"), ("--rate", "fast"), ("--clock", "slow")):
        with pytest.raises(ConfigError) as run_error:
            read_setting(_field_of(flag), bad)
        with pytest.raises(argparse.ArgumentError) as broker_error:
            parser.parse_args(["--run", "r", flag, bad])
        assert str(run_error.value) in str(broker_error.value)


def _field_of(flag: str) -> str:
    return next(s.field for s in SETTINGS if s.flag == flag)


def test_every_setting_the_run_hands_the_broker_parses_there_to_the_runs_value():
    """broker/cli.py's flags that `vogs-cp run` shares: the settings marked to_broker and --shared-medium, as
    the launcher writes them (broker_argv), give the broker the run's channel, clock, speed, seed and file."""
    from vogs_cp.broker import cli as broker_cli
    from vogs_cp.broker.channel import preset

    config = RunConfig(channel="dsrc", rate_bps=27e6, latency_ms=12.5, jitter_ms=3.0, loss=0.25, range_m=150.0,
                       queue_age_ms=80.0, shared_medium=True, clock="realtime", speed=0.5, seed=7,
                       zenoh_config="router.json5")
    shared = [s.field for s in SETTINGS if s.to_broker]
    assert [f for f in shared if getattr(config, f) == getattr(RunConfig(), f)] == []  # each one set here
    parser = argparse.ArgumentParser()
    broker_cli.add_arguments(parser)
    args = parser.parse_args(["--run", "r", *broker_argv(config)])
    assert broker_cli.channel_config_from_args(args) == preset(
        "dsrc", rate_bps=27e6, latency_ms=12.5, jitter_ms=3.0, loss=0.25, range_m=150.0, queue_age_ms=80.0,
        shared_medium=True)
    assert (args.clock, args.speed, args.seed, str(args.zenoh_config)) == ("realtime", 0.5, 7, "router.json5")
    assert set(shared) == {"channel", "rate_bps", "latency_ms", "jitter_ms", "loss", "range_m", "queue_age_ms",
                           "clock", "speed", "seed", "zenoh_config"}  # a new one needs a line above
