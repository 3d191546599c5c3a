"""bf16 autocast training (export.train.loop): bf16 arithmetic in the forward pass, fp32 master
weights, gradients and losses, exact resume, and a resume at another precision refused."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch", reason="needs the 'export' extra: pip install '.[export]'")

from export.train.loop import Bf16Forward, Budget, LoopSpec, read_log, run_loop  # noqa: E402
from transnet_infer.errors import InputError  # noqa: E402


def _toy(seed: int = 0):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(8, 32), torch.nn.ReLU(), torch.nn.Linear(32, 2))


def test_forward_runs_the_matrix_products_in_bf16_and_returns_fp32():
    lin = torch.nn.Linear(64, 16)
    x = torch.randn(5, 64, generator=torch.Generator().manual_seed(1))
    out = Bf16Forward(lin)(x)
    assert out.dtype == torch.float32
    # Reference computed another way: the operands rounded to bf16, the product in float64.
    ref = x.bfloat16().double() @ lin.weight.bfloat16().double().T + lin.bias.bfloat16().double()
    exact = x.double() @ lin.weight.double().T + lin.bias.double()
    assert torch.allclose(out.double(), ref, atol=2e-2)
    assert not torch.allclose(out.double(), exact, atol=1e-6)  # it really ran in bf16


def test_weights_and_gradients_stay_fp32_and_nested_outputs_are_cast():
    class Two(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.a = torch.nn.Linear(4, 3)

        def forward(self, x):
            y = self.a(x)
            return {"y": y, "pair": (y.sum(dim=1), torch.arange(3))}

    net = Two()
    out = Bf16Forward(net)(torch.randn(2, 4))
    assert out["y"].dtype == torch.float32 and out["pair"][0].dtype == torch.float32
    assert out["pair"][1].dtype == torch.int64  # integers untouched
    out["y"].square().mean().backward()
    assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32 for p in net.parameters())
    assert list(Bf16Forward(net).state_dict()) == [f"model.{k}" for k in net.state_dict()]


def _train(out_dir, precision: str, max_steps=None, epochs: int = 6):
    model = _toy()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    g = torch.Generator().manual_seed(3)
    X, W = torch.randn(64, 8, generator=g), torch.randn(8, 2, generator=g)
    Y = X @ W

    def make_batch(epoch, items):
        idx = torch.as_tensor(items)
        return X[idx], Y[idx]

    def loss_fn(m, batch):
        pred = m(batch[0])
        assert pred.dtype == torch.float32
        loss = (pred - batch[1]).square().mean()
        return loss, {"mse": loss}

    spec = LoopSpec(epochs, 8, 0, 5, {"toy": 1}, precision)
    return run_loop(out_dir, model, opt, sched, 64, make_batch, loss_fn, spec, Budget(None), max_steps=max_steps)


def test_bf16_training_learns_and_resumes_exactly(tmp_path):
    assert _train(tmp_path / "a", "bf16").finished
    losses = [r["loss"] for r in read_log(tmp_path / "a" / "log.jsonl")]
    assert losses[-1] < 0.2 * losses[0], losses
    _train(tmp_path / "b", "bf16", max_steps=13)
    _train(tmp_path / "b", "bf16")
    assert [r["loss"] for r in read_log(tmp_path / "b" / "log.jsonl")] == losses
    _train(tmp_path / "c", "fp32")
    assert [r["loss"] for r in read_log(tmp_path / "c" / "log.jsonl")] != losses  # the precision matters


def test_resume_at_another_precision_is_refused_and_unknown_precision_named(tmp_path):
    _train(tmp_path / "a", "bf16", max_steps=2)
    with pytest.raises(InputError, match="precision"):
        _train(tmp_path / "a", "fp32")
    with pytest.raises(InputError, match="precision"):
        _train(tmp_path / "x", "fp16")
