"""A sender's load shedding under the real-time clock (agents/runtime/shedding.py)."""

from vogs_cp.agents.runtime.shedding import MAX_STRIDE, LoadShedder

DEADLINE = 100.0


def _feed(shedder: LoadShedder, late_at, frames: int, *, by: str = "stride") -> list[int]:
    """Run ``frames`` encoded frames; ``late_at(value, i)`` says whether frame i is late at that value of
    ``by`` (the shedder's ``stride`` or ``level``) -> that value after each frame."""
    values = []
    for i in range(frames):
        shedder.record(done_ms=150.0 if late_at(getattr(shedder, by), i) else 60.0, deadline_ms=DEADLINE)
        values.append(getattr(shedder, by))
    return values


def test_a_sender_in_time_keeps_every_frame():
    shedder = LoadShedder()
    assert _feed(shedder, lambda stride, i: False, 50) == [1] * 50
    assert all(shedder.takes(frame) for frame in range(10))


def test_a_sender_late_now_and_then_keeps_every_frame():
    """Late 1 frame in 4: 0.75 packets in time per frame beat the 0.5 of stride 2."""
    assert set(_feed(LoadShedder(), lambda stride, i: i % 4 == 0, 80)) == {1}


def test_a_sender_late_at_every_stride_below_three_takes_one_frame_in_three():
    strides = _feed(LoadShedder(), lambda stride, i: stride < 3, 60)
    assert strides[0] == 1  # one late frame is not a pattern
    assert strides.count(3) > 40  # it settles at 3 and only now and then tries a smaller stride again
    assert max(strides) <= MAX_STRIDE


def test_a_shedding_sender_tries_every_frame_again_once_the_load_is_gone():
    shedder = LoadShedder()
    _feed(shedder, lambda stride, i: True, 10)
    assert shedder.stride > 1
    assert _feed(shedder, lambda stride, i: False, 40)[-1] == 1


def test_senders_at_one_stride_interleave():
    """Phases 0 to 3 at stride 2: each frame is taken by half of the senders, never by none."""
    senders = [LoadShedder(phase=p, stride=2) for p in range(4)]
    for frame in range(8):
        assert sum(s.takes(frame) for s in senders) == 2
    assert [s.takes(5) for s in senders] == [False, True, False, True]


def test_the_shed_reason_names_the_encode_stage_and_the_stride():
    assert LoadShedder(stride=3).reason().startswith("encode: shed (this sender takes 1 frame in 3")


def test_a_late_sender_with_a_fallback_steps_to_it_before_skipping_any_frame():
    """Late on its own checkpoint, in time on the fallback: every frame taken, on the fallback."""
    shedder = LoadShedder(fallback=True)
    levels = _feed(shedder, lambda level, i: level == 0, 60, by="level")
    assert max(levels) == 1 and levels.count(1) > 40  # settles on the fallback, tries its own now and then
    assert shedder.stride == 1 and shedder.on_fallback and all(shedder.takes(f) for f in range(8))


def test_a_sender_late_on_its_fallback_too_then_sheds_frames_on_it():
    shedder = LoadShedder(fallback=True)
    _feed(shedder, lambda level, i: level < 2, 8, by="level")
    assert shedder.on_fallback and shedder.stride == 2
    assert shedder.max_level == MAX_STRIDE  # the fallback's step comes on top of the strides


def test_a_fallback_ego_never_sheds_and_comes_back_once_in_time():
    """An ego (max_stride 1) has two levels: its checkpoint and the fallback; it never skips by choice."""
    ego = LoadShedder(fallback=True, max_stride=1)
    assert set(_feed(ego, lambda level, i: True, 30, by="level")) == {0, 1}
    assert ego.stride == 1 and ego.on_fallback
    assert _feed(ego, lambda level, i: False, 20, by="level")[-1] == 0
    assert not ego.on_fallback
