import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_oat.normalize import ActionNormalizer


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 8), st.integers(2, 50), st.integers(0, 2**31 - 1))
def test_round_trip_and_range(dim, n, seed):
    g = torch.Generator().manual_seed(seed)
    actions = torch.randn(n, dim, generator=g) * 3 + 1
    norm = ActionNormalizer.fit(actions)
    y = norm.normalize(actions)
    assert y.min() >= -1 - 1e-6 and y.max() <= 1 + 1e-6
    assert torch.allclose(norm.unnormalize(y), actions, atol=1e-5)


def test_constant_dims_map_to_zero():
    actions = torch.tensor([[0.0, 1.0], [2.0, 1.00001]])
    norm = ActionNormalizer.fit(actions)
    assert torch.all(norm.normalize(actions)[:, 1] == 0)
    assert torch.allclose(norm.unnormalize(norm.normalize(actions)), actions, atol=1e-4)


def test_statistics_are_saved_with_the_module():
    norm = ActionNormalizer.fit(torch.tensor([[0.0, 0.0], [1.0, 1e-6]]))
    other = ActionNormalizer(torch.zeros(2), torch.ones(2))
    other.load_state_dict(norm.state_dict())
    x = torch.tensor([[0.5, 0.0]])
    assert torch.equal(other.normalize(x), norm.normalize(x))
    assert set(norm.state_dict()) == {"low", "high"}


def test_bad_shapes_and_values():
    norm = ActionNormalizer.fit(torch.rand(5, 3))
    with pytest.raises(ValueError, match=r"expected actions \[\.\.\., 3\]"):
        norm.normalize(torch.rand(4, 2))
    with pytest.raises(ValueError, match="NaN"):
        ActionNormalizer.fit(torch.tensor([[float("nan")], [1.0]]))
    with pytest.raises(ValueError, match="non-empty"):
        ActionNormalizer.fit(torch.rand(0, 3))
