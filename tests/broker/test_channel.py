"""The pure channel model, driven with an injected clock (integer nanoseconds)."""

from __future__ import annotations

import math

import pytest

from vogs_cp.broker.channel import (
    DELIVERED,
    LOST,
    PRESETS,
    ChannelConfig,
    ChannelConfigError,
    ChannelModel,
    LinkParams,
    preset,
)

MS = 1_000_000  # ns


def _model(*, shared_medium: bool = False, seed: int = 0, **link: object) -> ChannelModel:
    return ChannelModel(ChannelConfig("test", LinkParams(**link), shared_medium=shared_medium), seed=seed)


def test_delivery_time_is_send_plus_serialisation_plus_latency_exactly():
    model = _model(rate_bps=8e6, latency_ms=5.0)  # 1 byte per microsecond
    fate = model.submit(sender="a", receiver="b", n_bytes=1000, t_send_ns=10 * MS)
    # 10 ms + 8 * 1000 / 8e6 s (= 1 ms) + 5 ms
    assert fate.status == DELIVERED and fate.reason is None
    assert fate.t_delivery_ns == 16 * MS
    assert fate.latency_ms == 6.0
    assert fate.queue_delay_ms == 0.0


def test_back_to_back_packets_queue_behind_each_other():
    model = _model(rate_bps=8e6, latency_ms=2.0)
    fates = [model.submit(sender="a", receiver="b", n_bytes=2000, t_send_ns=0) for _ in range(3)]
    # each takes 2 ms on the wire; the k-th waits 2k ms for the link
    assert [f.t_delivery_ns for f in fates] == [4 * MS, 6 * MS, 8 * MS]
    assert [f.queue_delay_ms for f in fates] == [0.0, 2.0, 4.0]
    # a packet sent after the link went idle does not wait: max(send, link free)
    late = model.submit(sender="a", receiver="b", n_bytes=2000, t_send_ns=100 * MS)
    assert late.t_delivery_ns == 104 * MS and late.queue_delay_ms == 0.0
    # another directed link has its own queue
    other = model.submit(sender="b", receiver="a", n_bytes=2000, t_send_ns=0)
    assert other.t_delivery_ns == 4 * MS


def _last_delivery_ns(model: ChannelModel, senders: list[str], *, n: int, n_bytes: int) -> dict[str, int]:
    last = {}
    for k in range(n):
        for sender in senders:
            fate = model.submit(sender=sender, receiver="ego", n_bytes=n_bytes, t_send_ns=k * MS)
            assert fate.delivered
            last[sender] = fate.t_delivery_ns
    return last


def test_shared_medium_halves_each_senders_throughput_with_two_senders():
    n, n_bytes, rate = 50, 10_000, 8e6  # 10 ms per packet: the medium is saturated
    alone = _last_delivery_ns(_model(rate_bps=rate, shared_medium=True), ["a"], n=n, n_bytes=n_bytes)
    both = _last_delivery_ns(_model(rate_bps=rate, shared_medium=True), ["a", "b"], n=n, n_bytes=n_bytes)
    throughput_alone = n * n_bytes / alone["a"]
    for sender in ("a", "b"):
        assert n * n_bytes / both[sender] == pytest.approx(throughput_alone / 2, rel=0.02)
    # without the shared medium the two links do not slow each other down
    apart = _last_delivery_ns(_model(rate_bps=rate), ["a", "b"], n=n, n_bytes=n_bytes)
    assert apart == {"a": alone["a"], "b": alone["a"]}


def test_shared_medium_is_only_shared_by_senders_in_range_of_each_other():
    model = _model(rate_bps=8e6, shared_medium=True, range_m=100.0)
    model.set_position("a", (0.0, 0.0))
    model.set_position("b", (500.0, 0.0))  # cannot hear a
    model.set_position("ego", (50.0, 0.0))
    fa = model.submit(sender="a", receiver="ego", n_bytes=10_000, t_send_ns=0, distance_m=50.0)
    fb = model.submit(sender="b", receiver="far", n_bytes=10_000, t_send_ns=0, distance_m=50.0)
    assert fa.t_delivery_ns == fb.t_delivery_ns == 10 * MS
    model.set_position("c", (10.0, 0.0))  # hears a: waits for it
    fc = model.submit(sender="c", receiver="ego", n_bytes=10_000, t_send_ns=0, distance_m=40.0)
    assert fc.t_delivery_ns == 20 * MS and fc.queue_delay_ms == 10.0


@pytest.mark.parametrize("distance_m", [0.0, 60.0, 100.0, 140.0])
def test_loss_frequency_within_binomial_bounds(distance_m):
    params = dict(loss=0.1, pdr_midpoint_m=100.0, pdr_slope_per_m=0.05)
    model = _model(seed=7, **params)
    p_loss = 1.0 - LinkParams(**params).delivery_ratio(distance_m)
    # hand-computed: 1 - 0.9 / (1 + exp(0.05 * (d - 100)))
    assert p_loss == pytest.approx(1.0 - 0.9 / (1.0 + math.exp(0.05 * (distance_m - 100.0))))
    n = 4000
    lost = sum(
        not model.submit(
            sender="a", receiver="b", n_bytes=100, t_send_ns=k * MS, distance_m=distance_m
        ).delivered
        for k in range(n)
    )
    sigma = math.sqrt(n * p_loss * (1.0 - p_loss))
    assert abs(lost - n * p_loss) <= 4.5 * sigma + 1


def test_lost_packets_carry_reason_loss_and_no_delivery_time():
    model = _model(loss=1.0)
    fate = model.submit(sender="a", receiver="b", n_bytes=10, t_send_ns=0)
    assert (fate.status, fate.reason, fate.t_delivery_ns, fate.latency_ms) == (LOST, "loss", None, None)


def test_nothing_beyond_the_range_cutoff_is_delivered():
    model = _model(range_m=70.0)
    fates = [
        model.submit(sender="a", receiver="b", n_bytes=10, t_send_ns=0, distance_m=d)
        for d in (70.0001, 80.0, 1e4)
    ]
    assert all(f.status == LOST and f.reason == "range" for f in fates)
    assert model.submit(sender="a", receiver="b", n_bytes=10, t_send_ns=0, distance_m=70.0).delivered
    # distances also come from beacon positions
    model.set_position("a", (0.0, 0.0))
    model.set_position("b", (60.0, 80.0))  # 100 m
    assert model.submit(sender="a", receiver="b", n_bytes=10, t_send_ns=0).reason == "range"


def test_packet_older_than_the_queue_age_is_dropped_and_reported():
    model = _model(rate_bps=8e6, queue_age_ms=15.0)  # 10_000 bytes: 10 ms on the wire
    fates = [model.submit(sender="a", receiver="b", n_bytes=10_000, t_send_ns=0) for _ in range(4)]
    # waits 0, 10 ms: sent; the third would wait 20 ms > 15 ms: dropped without airtime, so the
    # fourth also waits 20 ms and is dropped too
    assert [f.status for f in fates] == [DELIVERED, DELIVERED, LOST, LOST]
    assert [f.reason for f in fates[2:]] == ["queue_age", "queue_age"]
    assert [f.queue_delay_ms for f in fates] == [0.0, 10.0, 20.0, 20.0]
    # the dropped packets took no airtime: a packet at 12 ms waits only until 20 ms
    fresh = model.submit(sender="a", receiver="b", n_bytes=10_000, t_send_ns=12 * MS)
    assert fresh.delivered and fresh.queue_delay_ms == 8.0 and fresh.t_delivery_ns == 30 * MS


def test_jitter_is_bounded_and_a_pure_function_of_seed_and_sequence():
    def run(seed: int) -> list[int]:
        model = _model(rate_bps=8e6, latency_ms=3.0, jitter_ms=2.0, loss=0.2, seed=seed)
        fates = [
            model.submit(sender="a", receiver="b", n_bytes=1000, t_send_ns=k * 10 * MS) for k in range(200)
        ]
        return [f.t_delivery_ns for f in fates]

    first = run(3)
    assert first == run(3)
    assert first != run(4)
    for k, t in enumerate(first):
        if t is not None:
            assert (k * 10 + 1 + 3) * MS <= t < (k * 10 + 1 + 3 + 2) * MS
    # a link's draws do not depend on other links' traffic
    busy = _model(rate_bps=8e6, latency_ms=3.0, jitter_ms=2.0, loss=0.2, seed=3)
    mixed = []
    for k in range(200):
        busy.submit(sender="c", receiver="d", n_bytes=1000, t_send_ns=k * 10 * MS)
        mixed.append(busy.submit(sender="a", receiver="b", n_bytes=1000, t_send_ns=k * 10 * MS).t_delivery_ns)
    assert mixed == first


def test_presets_and_overrides():
    assert set(PRESETS) == {"ideal", "dsrc", "dsrc-27", "cv2x"}
    assert PRESETS["dsrc"].link.rate_bps == 6e6
    assert PRESETS["dsrc-27"].link.rate_bps == 27e6
    assert PRESETS["cv2x"].link.rate_bps == 20e6 and PRESETS["cv2x"].link.latency_ms == 20.0
    ideal = ChannelModel(PRESETS["ideal"]).submit(sender="a", receiver="b", n_bytes=10**7, t_send_ns=5)
    assert ideal.t_delivery_ns == 5 and ideal.latency_ms == 0.0
    custom = preset("dsrc", latency_ms=7.5, shared_medium=True)
    assert custom.link.latency_ms == 7.5 and custom.link.rate_bps == 6e6 and custom.shared_medium
    assert PRESETS["dsrc"].link.latency_ms == 2.0  # presets are not mutated


def test_per_link_override():
    slow = LinkParams(rate_bps=8e3)
    config = ChannelConfig("x", LinkParams(), link_overrides=(("a", "b", slow),))
    model = ChannelModel(config)
    assert model.submit(sender="a", receiver="b", n_bytes=1, t_send_ns=0).t_delivery_ns == MS
    assert model.submit(sender="b", receiver="a", n_bytes=1, t_send_ns=0).t_delivery_ns == 0


def test_bad_parameters_raise_typed_errors():
    with pytest.raises(ChannelConfigError, match="channel preset 'wifi' is not one of ideal, dsrc"):
        preset("wifi")
    with pytest.raises(ChannelConfigError, match="channel loss 1.5 is not a probability"):
        LinkParams(loss=1.5)
    with pytest.raises(ChannelConfigError, match="channel rate_bps 0 must be a positive number"):
        LinkParams(rate_bps=0)
    with pytest.raises(ChannelConfigError, match="channel latency_ms -1.0 must be a non-negative"):
        preset("dsrc", latency_ms=-1.0)
    with pytest.raises(ChannelConfigError, match=r"channel parameter\(s\) bandwidth unknown"):
        preset("dsrc", bandwidth=1)
