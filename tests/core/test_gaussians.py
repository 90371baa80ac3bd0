"""The Gaussians record: validation names the field, selection, concatenation, dtype and device moves."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from vogs_cp_core import EMPTY_CHANNEL, EMPTY_LABEL, FLOATS_PER_GAUSSIAN, NUM_CLASSES, Gaussians


def _fields(p: int = 4, dtype=torch.float32) -> dict[str, torch.Tensor]:
    return {
        "means": torch.arange(p * 3, dtype=dtype).reshape(p, 3),
        "scales": torch.ones(p, 3, dtype=dtype),
        "rotations": torch.tensor([[1.0, 0, 0, 0]] * p, dtype=dtype),
        "opacities": torch.linspace(0, 1, p, dtype=dtype),
        "semantics": torch.zeros(p, NUM_CLASSES, dtype=dtype),
    }


def test_constants_follow_the_paper():
    assert NUM_CLASSES == 13 and EMPTY_LABEL == 13 and EMPTY_CHANNEL == 12
    assert FLOATS_PER_GAUSSIAN == 24  # 96 bytes at fp32


@pytest.mark.parametrize(
    ("name", "bad", "message"),
    [
        ("scales", torch.ones(4, 2), r"Gaussians.scales must have shape \[4, 3\], got \[4, 2\]"),
        ("rotations", torch.ones(4, 3), r"Gaussians.rotations must have shape \[4, 4\], got \[4, 3\]"),
        ("opacities", torch.ones(4, 1), r"Gaussians.opacities must have shape \[4\], got \[4, 1\]"),
        ("semantics", torch.ones(4, 12), r"Gaussians.semantics must have shape \[4, 13\], got \[4, 12\]"),
        ("semantics", torch.ones(3, 13), r"Gaussians.semantics must have shape \[4, 13\], got \[3, 13\]"),
    ],
)
def test_wrong_shape_names_the_field(name, bad, message):
    fields = _fields()
    fields[name] = bad
    with pytest.raises(ValueError, match=message):
        Gaussians(**fields)


def test_integer_dtype_names_the_field():
    fields = _fields()
    fields["opacities"] = torch.ones(4, dtype=torch.int64)
    with pytest.raises(TypeError, match=r"Gaussians.opacities must be a floating tensor, got torch.int64"):
        Gaussians(**fields)


def test_mixed_dtypes_name_the_field():
    fields = _fields()
    fields["semantics"] = fields["semantics"].double()
    with pytest.raises(
        TypeError, match=r"Gaussians.semantics is torch.float64 on cpu, means is torch.float32"
    ):
        Gaussians(**fields)


def test_non_tensor_names_the_field():
    fields = _fields()
    fields["scales"] = [[1.0, 1.0, 1.0]] * 4
    with pytest.raises(TypeError, match=r"Gaussians.scales must be a torch.Tensor, got list"):
        Gaussians(**fields)


def test_is_frozen():
    g = Gaussians(**_fields())
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.means = torch.zeros(4, 3)


def test_len_and_selection_by_mask_index_and_slice():
    g = Gaussians(**_fields(5))
    assert len(g) == 5
    mask = torch.tensor([True, False, True, False, True])
    assert torch.equal(g[mask].means, g.means[[0, 2, 4]])
    assert torch.equal(g[torch.tensor([4, 1])].opacities, g.opacities[[4, 1]])
    assert len(g[1:3]) == 2 and torch.equal(g[1:3].means, g.means[1:3])
    assert len(g[torch.zeros(5, dtype=torch.bool)]) == 0
    # every field selected alike, repeats, negative indices and an index out of range as in torch
    for index in (mask, torch.tensor([4, 1, 1]), torch.tensor([-1, 0]), torch.tensor([], dtype=torch.long)):
        for got, field in zip(g[index].as_tuple(), g.as_tuple()):
            assert torch.equal(got, field[index])
    with pytest.raises(IndexError):
        g[torch.tensor([5])]


def test_cat_stacks_in_order_and_rejects_an_empty_list():
    a, b = Gaussians(**_fields(2)), Gaussians(**_fields(3))
    c = Gaussians.cat([a, b])
    assert len(c) == 5
    assert torch.equal(c.means, torch.cat((a.means, b.means)))
    assert torch.equal(c.semantics[2:], b.semantics)
    with pytest.raises(ValueError, match="Gaussians.cat needs at least one set"):
        Gaussians.cat([])


def test_empty_to_and_detach():
    e = Gaussians.empty(dtype=torch.float64)
    assert len(e) == 0 and e.dtype == torch.float64 and e.semantics.shape == (0, NUM_CLASSES)
    g = Gaussians(**_fields()).to(dtype=torch.float64)
    assert all(t.dtype == torch.float64 for t in g.as_tuple())
    assert g.device == torch.device("cpu")
    leaf = Gaussians(**{k: v.requires_grad_(True) for k, v in _fields().items()})
    assert not any(t.requires_grad for t in leaf.detach().as_tuple())
