"""A process's counts as it ended (vogs_cp/final_counts.py) are the summary's word over its last Stats."""

from types import SimpleNamespace

from vogs_cp.agents.launch.launcher import _dropped
from vogs_cp.final_counts import counts_path, read_final_counts, write_final_counts


def test_final_counts_round_trip_and_a_broken_file_reads_as_none(tmp_path):
    write_final_counts(tmp_path, "broker", dropped={"tx/signature": 3}, late_control={"flush": 2})
    assert read_final_counts(tmp_path, "broker") == {"dropped": {"tx/signature": 3}, "late_control": {"flush": 2}}
    counts_path(tmp_path, "941").write_text("{not json")
    assert read_final_counts(tmp_path, "941") is None
    assert read_final_counts(tmp_path, "1261") is None
    write_final_counts(None, "broker", dropped={"x/y": 1})  # no output folder: nothing written, nothing raised


def test_the_summary_takes_a_process_s_final_counts_over_its_last_stats(tmp_path):
    """The broker refused 258 messages, 23 of them before its last Stats: the summary says 258."""
    heard = SimpleNamespace(dropped={"broker": {"tx/signature": 23}, "941": {"beacon/replay": 1}}, forged=0)
    launch = SimpleNamespace(heard=heard, out=tmp_path, children={"broker": None, "941": None, "493": None},
                             bus=SimpleNamespace(dropped={"tx/queue_full": 2}))
    write_final_counts(tmp_path, "broker", dropped={"tx/signature": 258})
    write_final_counts(tmp_path, "493", dropped={})
    assert _dropped(launch) == {"broker": {"tx/signature": 258}, "941": {"beacon/replay": 1},
                                "launcher": {"tx/queue_full": 2}}  # the launcher's own queue's refusals too
