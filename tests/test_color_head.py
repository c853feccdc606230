"""The colour head cannot saturate out of learning (issue 19's white head on a turning clip)."""

import pytest
import torch

from framework.training.saturation import saturation_warning
from framework.training.trainer import Trainer
from plugins.fields.heads import (COLOR_GUARD_WEIGHT, COLOR_MARGIN, COLOR_PAD, ColorHead,
                                  ColorHeadConfig, color_activation, widened_sigmoid)
from tests.sphere_dataset import make_cfg


def test_widened_sigmoid_reaches_0_and_1_at_finite_inputs():
    x = torch.tensor([-COLOR_MARGIN, 0.0, COLOR_MARGIN], dtype=torch.float64)
    y = widened_sigmoid(x)
    assert y[0] < 0.0 < y[1] == pytest.approx(0.5) and y[2] > 1.0
    assert widened_sigmoid(torch.tensor([-1e9, 1e9])).tolist() == pytest.approx(
        [-COLOR_PAD, 1 + COLOR_PAD])


def test_guard_gradient_is_the_penalty_gradient_checked_by_finite_differences():
    """backward = d/dx [widened_sigmoid(x) . g + w/2 mean((x - clamp(x, +-m))^2)]."""
    torch.manual_seed(0)
    x = (torch.randn(64, 3, dtype=torch.float64) * 8).requires_grad_(True)
    g = torch.randn(64, 3, dtype=torch.float64)

    def explicit(v):
        excess = v - v.clamp(-COLOR_MARGIN, COLOR_MARGIN)
        return (widened_sigmoid(v) * g).sum() + 0.5 * COLOR_GUARD_WEIGHT * (excess ** 2).mean()

    (color_activation(x) * g).sum().backward()
    assert torch.autograd.gradcheck(explicit, (x.detach().clone().requires_grad_(True),))
    ref = torch.autograd.grad(explicit(x), x)[0]
    assert torch.allclose(x.grad, ref, atol=1e-12)
    # a saturated input still gets a gradient that points back into the learning range
    far = torch.tensor([60.0, -60.0], requires_grad=True)
    color_activation(far).sum().backward()
    assert far.grad[0] > 0 and far.grad[1] < 0  # descending moves both towards the range


def test_inference_traces_the_plain_activation():
    x = torch.linspace(-20, 20, 11)
    with torch.no_grad():
        assert torch.equal(color_activation(x), widened_sigmoid(x))


def _push_every_colour_up(activation, steps: int = 400) -> torch.Tensor:
    """Issue 19's trap, reduced to the colour head: while the opacity is low (0.05) every
    rendered pixel is too dark and every colour is pushed up, and Adam (lr 1e-2, eps 1e-15, the
    trainer's settings) keeps its steps full-sized however small the sigmoid's gradient gets.
    Returns the head's pre-activations at the end."""
    torch.manual_seed(0)
    head = ColorHead(ColorHeadConfig(feature_dim=8, hidden_dim=32, num_layers=2,
                                     color_code=False), code_dim=0)
    features = torch.randn(256, 8)
    target = torch.rand(256, 3) * 0.8 + 0.1
    optimizer = torch.optim.Adam(head.parameters(), lr=1e-2, betas=(0.9, 0.99), eps=1e-15)
    for _ in range(steps):
        loss = torch.nn.functional.mse_loss(0.05 * activation(head.net(features)), target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        return head.net(features)


def test_the_guarded_head_stays_where_it_learns_a_plain_sigmoid_does_not():
    plain = _push_every_colour_up(torch.sigmoid)
    assert plain.abs().max() > 30  # sigmoid(30) is 1.0 in float32: a zero gradient there
    assert (torch.sigmoid(plain) == 1.0).any()
    guarded = _push_every_colour_up(color_activation)
    assert guarded.abs().max() < COLOR_MARGIN + 0.5
    s = torch.sigmoid(guarded)
    assert (s * (1 - s)).min() > 1e-4  # every output still passes a gradient


def test_the_trainer_reports_the_saturated_share(sphere, tmp_path):
    cfg = make_cfg(sphere, tmp_path, "train.steps=2")
    trainer = Trainer(cfg, sphere, tmp_path, "cpu")
    field = trainer.graph.field
    with torch.no_grad():  # visible everywhere, colour pinned at white: all saturated
        field.density_net[-1].bias[0].fill_(10.0)
        field.color_head.net[-1].bias.fill_(40.0)
    assert trainer.check_saturation(None) == 1.0
    with torch.no_grad():
        field.color_head.net[-1].weight.zero_()
        field.color_head.net[-1].bias.fill_(0.0)
    assert trainer.check_saturation(None) == 0.0


def test_the_warning_names_the_share_and_the_step():
    assert saturation_warning(0.3, 10) == ""
    assert saturation_warning(float("nan"), 10) == ""
    line = saturation_warning(0.83, 250)
    assert "83%" in line and "step 250" in line and "train.lr" in line


def test_an_empty_batch_has_an_empty_gradient():
    x = torch.zeros(0, 3, requires_grad=True)
    color_activation(x).sum().backward()
    assert x.grad.shape == (0, 3)
