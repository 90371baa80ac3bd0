"""A run's codec as one object (protocol.codec_spec.CodecSpec) and the registry of codecs (protocol.codecs)."""

import numpy as np
import pytest
import torch
from protocol_strategies import packet, random_gaussians

from vogs_cp import protocol
from vogs_cp.protocol import codecs
from vogs_cp.protocol.codec_spec import CodecSpec


def test_the_registry_holds_one_codec_per_name_and_each_round_trips():
    assert tuple(codecs.REGISTRY) == protocol.CODECS
    g = random_gaussians(50, seed=3)
    for name, codec in codecs.REGISTRY.items():
        assert codec.name == name
        data = protocol.encode(packet(g), codec=name)
        assert protocol.decode(data).gaussians.means.shape == (50, 3)
        assert codec.sized_by_count(codec.options({})) == (name != "compact")  # range coding depends on the data


def test_a_spec_encodes_the_same_bytes_as_its_name_and_options():
    g = random_gaussians(200, seed=4)
    coarse = CodecSpec("compact", "coarse")
    assert protocol.encode(packet(g), codec=coarse) == protocol.encode(packet(g), codec="compact",
                                                                      **protocol.PRECISIONS["coarse"])
    assert protocol.encode(packet(g), codec=CodecSpec()) == protocol.encode(packet(g), codec="f32")
    assert protocol.bytes_per_gaussian(coarse) < protocol.bytes_per_gaussian(CodecSpec("compact"))


def test_the_record_names_every_option_so_a_coarse_run_is_told_from_a_full_one():
    full, coarse = CodecSpec("compact").record(), CodecSpec("compact", "coarse").record()
    assert full["options"].keys() == coarse["options"].keys()
    assert {k: coarse["options"][k] for k in protocol.PRECISIONS["coarse"]} == protocol.PRECISIONS["coarse"]
    assert full != coarse
    assert CodecSpec().record() == {"name": "f32", "precision": "full", "options": {}}
    assert CodecSpec("compact", "coarse").label() == "compact (coarse)"


@pytest.mark.parametrize("name, precision, what", [("f33", "full", "codec 'f33' is not one of"),
                                                   ("f32", "coarse", "precision coarse sets compact's bits"),
                                                   ("compact", "fine", "precision 'fine' is not one of")])
def test_a_bad_spec_is_refused_when_it_is_made(name, precision, what):
    with pytest.raises(protocol.ProtocolError, match=what):
        CodecSpec(name, precision)


def test_a_spec_carries_its_options_and_takes_no_others():
    with pytest.raises(protocol.ProtocolError, match="carries its options"):
        protocol.encode(packet(random_gaussians(5, seed=1)), codec=CodecSpec("compact"), top_k=3)


def test_a_senders_tx_line_records_the_codec_options():
    from vogs_cp.agents.runtime.sender import Sender
    from vogs_cp_core import VoxelGrid

    grid = VoxelGrid()
    receiver = protocol.PoseBeacon("493", 3, 300_000_000, np.eye(4), grid.range_min, grid.range_max, {})
    g = random_gaussians(100, seed=5)
    lines = {}
    for spec in (CodecSpec("compact", "coarse"), CodecSpec("compact"), CodecSpec("f32")):
        out = Sender("941", grid, spec, "confidence", 0, 70.0, (0.0, 0.0)).package(
            3, torch.eye(4, dtype=torch.float64), g, receiver)
        lines[spec.label()] = out.record.to_json()
    assert lines["compact (coarse)"]["codec_options"]["rotation_bits"] == 6
    assert lines["compact"]["codec_options"]["rotation_bits"] == 8
    assert "codec_options" not in lines["f32"]  # the float codecs have none
    assert {line["codec"] for line in lines.values()} == {"compact", "f32"}
