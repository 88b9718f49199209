"""The fast backend's opt-in C kernels (torchrl_sc.fast.native) against PyTorch, their
fallbacks, the switch, the surrogate / population paths that use them, and the lean
update's passes, which do not. Skipped when the backend is deleted (CI's core step)."""

import os
import subprocess
import sys
import textwrap
import warnings

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

fast = pytest.importorskip("torchrl_sc.fast")

from torchrl_sc.agents.ddpg import make_critic
from torchrl_sc.fast import _native_lib as native_lib
from torchrl_sc.fast import native
from torchrl_sc.fast.lean import FlatLayout, LeanNet
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.population import Population, make_actor


def _compiles() -> bool:
    before = native.enabled()
    native.set_enabled(True)
    try:
        return native.available()
    finally:
        native.set_enabled(before)


needs_native = pytest.mark.skipif(not _compiles(), reason="no C compiler on this machine")


@pytest.fixture(autouse=True)
def _kernels_on():
    fast.enable(kernels=True)  # conftest undoes it after each test


LAYOUTS = {
    "vector": ((7, 300), (300,)),
    "periodic": ((3, 5, 40), (5, 40)),
    "stacked": ((2, 6, 40), (2, 1, 40)),
    "none": ((4, 33), None),
}


def _reference(h, bias):
    z = h.double() + (0 if bias is None else bias.double())
    return F.elu(z)


def _rel_err(out, expected):
    """Error relative to max(|expected|, 1): float32 rounding of h + bias is ~6e-8 of it."""
    return ((out.double() - expected).abs() / expected.abs().clamp_min(1)).max().item()


@needs_native
@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_native_bias_elu_matches_torch_elu_in_every_layout(layout):
    h_shape, b_shape = LAYOUTS[layout]
    h = torch.randn(h_shape) * 4
    bias = None if b_shape is None else torch.randn(b_shape)
    expected = _reference(h, bias)
    out = native.bias_elu_(h, bias)
    assert out.data_ptr() == h.data_ptr()  # in place
    assert _rel_err(h, expected) < 2e-7


@needs_native
def test_native_bias_elu_covers_the_float_range_without_overflow():
    z = torch.linspace(-1e4, 1e4, 200_001)[None]
    expected = F.elu(z.double())
    native.bias_elu_(z, None)
    assert torch.isfinite(z).all()
    assert ((z.double() - expected).abs() / expected.abs().clamp_min(1)).max() < 1e-6


@needs_native
def test_native_bias_elu_bf16_is_the_rounded_fp32_result():
    h = (torch.randn(64, 300) * 3).bfloat16()
    bias = torch.randn(300).bfloat16()
    expected = F.elu(h.float() + bias.float()).bfloat16().float()
    native.bias_elu_(h, bias)
    # one bfloat16 rounding of (nearly) the same float: at most one unit in the last place
    assert ((h.float() - expected).abs() <= expected.abs() * 2**-7 + 1e-6).all()
    assert (h.float() == expected).float().mean() > 0.99


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_fallback_gives_the_native_result(layout, monkeypatch):
    h_shape, b_shape = LAYOUTS[layout]
    h = torch.randn(h_shape) * 4
    bias = None if b_shape is None else torch.randn(b_shape)
    expected = _reference(h, bias)
    # non-contiguous activations always take the PyTorch path
    h_t = h.transpose(-1, -2).contiguous().transpose(-1, -2)
    native.bias_elu_(h_t, bias)
    assert _rel_err(h_t, expected) < 2e-7
    monkeypatch.setitem(native_lib._state, "lib", None)  # as if no compiler were found
    h2 = h.clone()
    native.bias_elu_(h2, bias)
    assert _rel_err(h2, expected) < 2e-7


def test_bias_with_the_wrong_width_is_refused_before_any_work():
    h = torch.randn(4, 10)
    before = h.clone()
    with pytest.raises(ValueError, match="bias: last dim must match h's \\(10\\)"):
        native.bias_elu_(h, torch.randn(9))
    assert torch.equal(h, before)


def test_a_library_that_fails_its_self_check_is_not_used(monkeypatch):
    class Wrong:  # a "compiled" kernel that leaves its input alone
        def __getattr__(self, name):
            return lambda *args: None

    monkeypatch.setattr(native_lib, "_state", {"enabled": True})
    monkeypatch.setattr(native_lib, "load", lambda: Wrong())
    with pytest.warns(RuntimeWarning, match="self-check failed"):
        assert native.available() is False
    h = torch.tensor([[-1.0, 2.0]])
    native.bias_elu_(h, None)
    assert torch.allclose(h, F.elu(torch.tensor([[-1.0, 2.0]])))


_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(code: str, env: dict) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter on this checkout's ``torchrl_sc`` (the tests run in a
    temporary folder, where ``import torchrl_sc`` would find the installed copy)."""
    path = os.pathsep.join(p for p in (_ROOT, os.environ.get("PYTHONPATH", "")) if p)
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": path, **env},
        # a hang guard, not a speed check: beside two training runs, with the suite's
        # process group deprioritised, importing torch and compiling took over 120 s
        timeout=600,
    )


def test_without_a_compiler_it_warns_once_and_falls_back(tmp_path):
    proc = _run(
        """
        import warnings, torch
        from torchrl_sc.fast import native
        native.set_enabled(True)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ok = native.available()
            native.bias_elu_(torch.randn(3, 4), None)
            native.available()
        print(ok, len(caught), caught[0].message if caught else "")
        """,
        {"CC": str(tmp_path / "no-such-cc"), "TORCHRL_SC_CACHE_DIR": str(tmp_path / "cache")},
    )
    assert proc.returncode == 0, proc.stderr
    ok, count, message = proc.stdout.strip().split(" ", 2)
    assert (ok, count) == ("False", "1")
    assert "using PyTorch ops instead" in message


@pytest.mark.parametrize("how", ["default", pytest.param("env", marks=pytest.mark.slow)])
def test_kernels_are_off_by_default_and_the_env_switch_keeps_them_off(tmp_path, how):
    proc = _run(
        f"""
        import warnings
        import torchrl_sc.fast
        from torchrl_sc.fast import native
        torchrl_sc.fast.enable(kernels={how == "env"})
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            print(native.available())
        """,
        {"TORCHRL_SC_NATIVE": "0" if how == "env" else "1", "TORCHRL_SC_CACHE_DIR": str(tmp_path / "cache")},
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "False"
    assert not (tmp_path / "cache").exists()  # nothing was compiled


@pytest.mark.slow  # compiles the C kernels in a child process (~20 s on a quiet 2-core machine)
@needs_native
def test_compiled_library_is_cached_and_reused(tmp_path):
    code = """
        import time
        from torchrl_sc.fast import native
        native.set_enabled(True)
        t0 = time.perf_counter()
        assert native.available()
        print(time.perf_counter() - t0)
        """
    env = {"TORCHRL_SC_CACHE_DIR": str(tmp_path / "cache")}
    first = _run(code, env)
    assert first.returncode == 0, first.stderr
    libs = sorted((tmp_path / "cache").glob("activations-*.so"))
    assert len(libs) == 1
    mtime = libs[0].stat().st_mtime_ns
    second = _run(code, env)
    assert second.returncode == 0, second.stderr
    assert sorted((tmp_path / "cache").glob("*")) == libs  # no temp files left, nothing rebuilt
    assert libs[0].stat().st_mtime_ns == mtime


def _q(critic, obs, action):
    """The critic module's Q (either architecture), as the TorchRL module computes it."""
    td = TensorDict(observation=obs, action=action, batch_size=obs.shape[:-1])
    return critic(td).get("state_action_value")


@pytest.mark.parametrize("arch", ["authors", "text"])
@pytest.mark.parametrize("dtype", [None, torch.bfloat16])
def test_surrogate_is_the_same_with_and_without_the_native_kernel(dtype, arch, monkeypatch):
    pop = Population.from_factory(lambda: make_actor(11, 3), 6)
    critic = make_critic(11, 3, arch=arch)
    states = torch.randn(700, 11)
    fitness = CriticFitness(critic, k=700, chunk_size=128, dtype=dtype, backend="fast")
    with_native = fitness.evaluate(pop, states=states)
    monkeypatch.setitem(native_lib._state, "lib", None)
    without = fitness.evaluate(pop, states=states)
    tol = 1e-6 if dtype is None else 2e-2
    assert torch.allclose(with_native, without, atol=tol, rtol=0)
    # and both agree with the critic module itself (autograd-free reference)
    with torch.no_grad():
        ref = torch.stack([_q(critic, states, pop.individual(i).module(states)).mean() for i in range(6)])
    assert torch.allclose(without, ref, atol=1e-5 if dtype is None else 5e-2)


@pytest.mark.parametrize("arch", ["authors", "text"])
def test_lean_passes_are_the_same_with_and_without_the_native_kernels(arch, monkeypatch):
    """The lean update's passes do not use the C kernels: with and without them, one
    critic or a stack, the same outputs and gradients (and the critic module's Q)."""
    critic = make_critic(11, 3, arch=arch)
    params = TensorDict.from_module(critic)
    tensors = list(params.values(True, True))
    stacked = torch.stack([params.detach(), params.detach() * 0.5]).contiguous()
    layout = FlatLayout({"one": (tensors, None), "stack": (list(stacked.values(True, True)), None)})
    nets = [LeanNet.from_module(critic, params, layout), LeanNet.from_module(critic, stacked, layout)]
    x, g = torch.randn(256, 14), torch.randn(2, 256, 1)

    def run():
        outs = []
        with torch.no_grad():
            for net, grad in zip(nets, (g[0], g)):
                out, saved = net.forward(x)
                gx = net.backward(saved, grad, input_rows=slice(None), input_cols=slice(11, None))
                outs += [out, gx]
        return [*outs, layout.grads.clone()]

    with_native = run()
    monkeypatch.setitem(native_lib._state, "lib", None)
    without = run()
    assert all(torch.equal(a, b) for a, b in zip(with_native, without, strict=True))
    assert with_native[-1].abs().sum() > 0
    with torch.no_grad():
        assert torch.allclose(with_native[0], _q(critic, x[:, :11], x[:, 11:]), atol=1e-5)
    torch.testing.assert_close(with_native[2][0], with_native[0], rtol=1e-5, atol=1e-6)  # the stack's first: the critic
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        native.bias_elu_(torch.randn(2, 3), None)  # the fallback never warns


@needs_native
@pytest.mark.parametrize("width", [64, 70, 5])
@pytest.mark.parametrize("tanh", [True, False])
def test_native_layer_norm_tanh_matches_torch(width, tanh):
    h = torch.randn(3, 9, width) * 5 + 2
    w, b = torch.randn(3, width), torch.randn(3, width)
    y = F.layer_norm(h.double(), (width,), eps=1e-6) * w.double()[:, None] + b.double()[:, None]
    expected = torch.tanh(y) if tanh else y
    out = native.layer_norm_tanh(h, w, b, 1e-6, tanh=tanh)
    assert out.data_ptr() == h.data_ptr()  # native: in place
    assert _rel_err(out, expected) < 2e-6


def test_layer_norm_tanh_keeps_autograd_and_refuses_bad_shapes():
    h = torch.randn(2, 4, 8, requires_grad=True)
    w = torch.randn(2, 8, requires_grad=True)
    b = torch.zeros(2, 8)
    out = native.layer_norm_tanh(h, w, b, 1e-5)
    assert out.data_ptr() != h.data_ptr()  # PyTorch path, out of place
    out.sum().backward()
    assert h.grad is not None and w.grad is not None and w.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="weight and bias of m \\* C elements"):
        native.layer_norm_tanh(torch.randn(2, 4, 8), torch.randn(3, 8), torch.randn(3, 8), 1e-5)


def test_population_forward_is_the_same_with_and_without_the_native_kernels(monkeypatch):
    pop = Population.from_factory(lambda: make_actor(11, 3), 5)
    shared, each = torch.randn(33, 11), torch.randn(5, 7, 11)
    with torch.no_grad():
        fast = pop(shared, per_individual=False), pop(each), pop.batched_policy()(each)
    monkeypatch.setitem(native_lib._state, "lib", None)
    with torch.no_grad():
        slow = pop(shared, per_individual=False), pop(each), pop.batched_policy()(each)
    for a, b in zip(fast, slow):
        assert torch.allclose(a, b, atol=2e-6, rtol=0)
    module = pop.individual(2).module
    assert torch.allclose(fast[0][2], module(shared), atol=2e-6, rtol=0)


def test_a_layer_norm_first_actor_leaves_the_callers_observations_alone():
    from torch import nn

    pop = Population.from_factory(lambda: nn.Sequential(nn.LayerNorm(5), nn.Tanh(), nn.Linear(5, 2)), 3)
    obs = torch.randn(3, 4, 5)
    before = obs.clone()
    with torch.no_grad():
        out = pop.batched_policy()(obs)
    assert torch.equal(obs, before)
    module = pop.individual(1)
    assert torch.allclose(out[1], module(obs[1]), atol=2e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("use_native", [True, False])
def test_bias_elu_linear_is_elu_then_the_one_output_layer(dtype, use_native, monkeypatch):
    if use_native and not native.available():
        pytest.skip("no C compiler on this machine")
    if not use_native:
        monkeypatch.setitem(native_lib._state, "lib", None)
    h = (torch.randn(37, 300) * 2).to(dtype)  # 300 = 18 * 16 + 12: the remainder loop too
    bias, weight, out_bias = torch.randn(300).to(dtype), torch.randn(1, 300).to(dtype), torch.randn(1).to(dtype)
    before = h.clone()
    out = native.bias_elu_linear(h, bias, weight, out_bias)
    expected = F.elu(h.double() + bias.double()) @ weight.double().t() + out_bias.double()
    assert out.dtype == torch.float32 and out.shape == (37, 1)
    assert torch.equal(h, before)  # the activations are not written
    assert (out.double() - expected).abs().max() < (2e-4 if dtype == torch.float32 else 2e-2)
    with pytest.raises(ValueError, match="weight of C elements"):
        native.bias_elu_linear(h, bias, torch.randn(1, 299).to(dtype), out_bias)


def _stack_reference(layers, x):
    """float64 PyTorch forward of the stack given to native.stacked_mlp."""
    acts = {"tanh": torch.tanh, "relu": torch.relu, "elu": F.elu, None: lambda z: z}
    y = x.double() if x.ndim == 3 else x.double().expand(layers[0][0].shape[0], *x.shape)
    for w, b, ln, act in layers:
        y = y @ w.double().transpose(1, 2)
        if b is not None:
            y = y + b.double()[:, None]
        if ln is not None:
            y = F.layer_norm(y, (y.shape[-1],), eps=ln[2]) * ln[0].double()[:, None] + ln[1].double()[:, None]
        y = acts[act](y)
    return y


def _random_stack(m, widths, norms, acts, bias=True):
    layers = []
    for k, n, norm, act in zip(widths[:-1], widths[1:], norms, acts):
        w = torch.randn(m, n, k) / k**0.5
        b = torch.randn(m, n) if bias else None
        ln = (torch.randn(m, n), torch.randn(m, n), 1e-5) if norm else None
        layers.append((w, b, ln, act))
    return layers


@needs_native
@pytest.mark.parametrize(
    "widths, norms, acts",
    [
        ((11, 64, 64, 3), (True, True, False), ("tanh", "tanh", "tanh")),  # the paper's actor
        ((5, 17, 33, 2), (False, True, False), ("relu", "elu", None)),  # partial vectors everywhere
        ((7, 400, 300, 8), (False, False, False), ("elu", "relu", "tanh")),  # wide, 4 x 4 and tail blocks
    ],
)
@pytest.mark.parametrize("rows", [1, 16, 37])  # a single row, one full block, blocks + a remainder
def test_stacked_mlp_matches_a_float64_forward(widths, norms, acts, rows):
    m = 3
    layers = _random_stack(m, widths, norms, acts, bias=widths[1] != 17)
    f = native.stacked_mlp(layers)
    per, shared = torch.randn(m, rows, widths[0]), torch.randn(rows, widths[0])
    for x in (per, shared, shared.expand(m, rows, widths[0])):
        out = f(x)
        assert out.shape == (m, rows, widths[-1])
        assert (out.double() - _stack_reference(layers, x)).abs().max() < 2e-5


@needs_native
def test_stacked_mlp_reads_the_tensors_at_each_call_and_checks_its_input():
    layers = _random_stack(2, (4, 20, 3), (True, False), ("tanh", None))
    f = native.stacked_mlp(layers)
    x = torch.randn(2, 5, 4)
    before = f(x)
    layers[1][0].mul_(2)  # an in-place change of a weight is seen by the next call
    after = f(x)
    assert (after.double() - _stack_reference(layers, x)).abs().max() < 2e-5
    assert not torch.allclose(before, after)
    with pytest.raises(ValueError, match=r"x must be \[2, R, 4\] or \[R, 4\]"):
        f(torch.randn(3, 5, 4))
    with pytest.raises(ValueError, match="activation must be one of"):
        native.stacked_mlp([(layers[0][0], None, None, "gelu")])
    with pytest.raises(ValueError, match="must chain"):
        native.stacked_mlp([layers[0], layers[0]])
    with pytest.raises(ValueError, match="m \\* out = 40 elements"):
        native.stacked_mlp([(layers[0][0], torch.randn(2, 19), None, None)])
    # tensors a kernel cannot read directly: the caller keeps its PyTorch path
    assert native.stacked_mlp([(layers[0][0].transpose(1, 2).contiguous().transpose(1, 2), None, None, None)]) is None
    assert native.stacked_mlp([(layers[0][0].double(), None, None, None)]) is None


def test_batched_policy_goes_native_only_without_autograd(monkeypatch):
    pop = Population.from_factory(lambda: make_actor(11, 3), 4)
    obs = torch.randn(4, 6, 11)
    calls = []
    real = native.stacked_mlp

    def counting(layers):
        f = real(layers)
        if f is None:
            return None

        def wrapped(x):
            calls.append(x.shape)
            return f(x)

        return wrapped

    monkeypatch.setattr(native, "stacked_mlp", counting)
    with torch.no_grad():
        fast = pop(obs)
    assert len(calls) == (1 if native.available() else 0)
    # the differentiable forward with parameters that need gradients: the PyTorch path
    params = pop.params.clone().apply_(lambda t: t.requires_grad_(True))
    out = pop.apply(params, obs)
    assert len(calls) == (1 if native.available() else 0)
    out.sum().backward()
    assert params.get(("0", "weight")).grad.abs().sum() > 0
    assert torch.allclose(out.detach(), fast, atol=2e-6, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("activation", ["elu", "relu", "tanh", None])
@pytest.mark.parametrize("use_native", [True, False])
def test_first_layer_is_the_shared_part_plus_the_small_product(dtype, activation, use_native, monkeypatch):
    if use_native and not native.available():
        pytest.skip("no C compiler on this machine")
    if not use_native:
        monkeypatch.setitem(native_lib._state, "lib", None)
    base, x, wx = torch.randn(6, 37) * 2, torch.randn(18, 3), torch.randn(37, 3)  # 37: a partial vector
    out = torch.empty(18, 37, dtype=dtype)
    native.first_layer(base, x, wx, activation, out)
    z = ((x.double() @ wx.double().t()).view(3, 6, 37) + base.double()).view(18, 37)
    expected = {"elu": F.elu, "relu": torch.relu, "tanh": torch.tanh, None: lambda v: v}[activation](z)
    assert _rel_err(out, expected) < (2e-6 if dtype == torch.float32 else 8e-3)
    with pytest.raises(ValueError, match="first_layer needs base"):
        native.first_layer(base, x[:17], wx, activation, out[:17])
    with pytest.raises(ValueError, match="activation must be one of"):
        native.first_layer(base, x, wx, "gelu", out)


@needs_native
@pytest.mark.skipif(__import__("platform").machine() not in ("x86_64", "AMD64"), reason="x86 vector widths")
@pytest.mark.parametrize("flags", [["-march=native", "-mno-avx512f"], ["-mno-avx"]])  # 8- and 4-float vectors
def test_narrower_vector_builds_give_the_same_results(flags, tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHRL_SC_CACHE_DIR", str(tmp_path))
    from torchrl_sc.fast import _build

    monkeypatch.setattr(_build, "_FLAG_SETS", (["-O3", "-ffp-contract=fast", "-fno-math-errno", *flags],))
    monkeypatch.setattr(native_lib, "_state", {"enabled": True})
    assert native.available()  # compiled with these flags, and its self-check passed
    layers = _random_stack(3, (11, 64, 37, 3), (True, True, False), ("tanh", "elu", "tanh"))
    x = torch.randn(3, 21, 11)
    assert (native.stacked_mlp(layers)(x).double() - _stack_reference(layers, x)).abs().max() < 2e-5
    h, bias, w = torch.randn(9, 300), torch.randn(300), torch.randn(1, 300)
    expected = F.elu(h.double() + bias.double()) @ w.double().t()
    assert (native.bias_elu_linear(h, bias, w, None).double() - expected).abs().max() < 2e-4


# no-such-cc is also test_without_a_compiler_it_warns_once_and_falls_back's case
@pytest.mark.parametrize(
    "cc",
    [
        pytest.param("/bin/false", marks=pytest.mark.slow),
        pytest.param("no-such-cc", marks=pytest.mark.slow),
        "empty-output",
    ],
)
def test_a_failed_compiler_probe_leaves_no_files_warns_once_and_falls_back(cc, tmp_path):
    if cc == "empty-output":  # "succeeds" without writing a library
        script = tmp_path / "fake-cc"
        script.write_text("#!/bin/sh\nexit 0\n")
        script.chmod(0o755)
        cc = str(script)
    elif cc == "no-such-cc":
        cc = str(tmp_path / "no-such-cc")
    cache = tmp_path / "cache"
    proc = _run(
        """
        import warnings, torch
        import torch.nn.functional as F
        from torchrl_sc.fast import FastPathWarning, native
        native.set_enabled(True)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ok = native.available()
            h = torch.tensor([[-1.0, 2.0]])
            native.bias_elu_(h, None)
            native.available()
        assert torch.allclose(h, F.elu(torch.tensor([[-1.0, 2.0]])))
        print(ok, len(caught), all(issubclass(w.category, FastPathWarning) for w in caught))
        """,
        {"CC": cc, "TORCHRL_SC_CACHE_DIR": str(cache)},
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["False", "1", "True"]
    assert [p.name for p in cache.iterdir()] == []  # no empty or partial library left behind


def _nan_at(t: torch.Tensor, *index) -> torch.Tensor:
    t = t.clone()
    t[index] = float("nan")
    return t


@needs_native
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_every_kernel_propagates_nan_as_pytorch_does(dtype):
    h = _nan_at(torch.randn(4, 40), 1, 3).to(dtype)
    out = native.bias_elu_(h.clone(), torch.randn(40).to(dtype))
    assert torch.equal(out.isnan(), h.isnan())
    q = native.bias_elu_linear(h, None, torch.randn(1, 40), None)
    assert q.isnan().squeeze(-1).tolist() == [False, True, False, False]
    q = native.bias_elu_linear(h, None, torch.randn(1, 40), None, layer_norm=(torch.ones(40), torch.zeros(40), 1e-5))
    assert q.isnan().squeeze(-1).tolist() == [False, True, False, False]
    base = _nan_at(torch.randn(2, 40), 0, 5)
    out = native.first_layer(base, torch.randn(6, 3), torch.randn(40, 3), "elu", torch.empty(6, 40, dtype=dtype))
    assert out.isnan().nonzero().tolist() == [[0, 5], [2, 5], [4, 5]]
    if dtype == torch.float32:
        g = _nan_at(torch.randn(2, 3, 40), 1, 2, 7)
        out = native.layer_norm_tanh(g.clone(), torch.ones(2, 40), torch.zeros(2, 40), 1e-5)
        assert out.isnan().any(-1).tolist() == [[False] * 3, [False, False, True]]
        for act in ("elu", "relu", "tanh"):
            w = _nan_at(torch.randn(2, 5, 4), 0, 1, 2)  # network 0, unit 1
            f = native.stacked_mlp([(w, torch.randn(2, 5), None, act)])
            assert torch.equal(
                f(torch.randn(2, 3, 4)).isnan(),
                torch.relu(w.sum(-1, keepdim=True)).isnan()[:, None, :, 0].expand(2, 3, 5),
            ), act


@pytest.mark.parametrize("arch", ["authors", "text"])
def test_a_nan_in_the_critics_first_layer_gives_nan_fitness_with_the_kernels_as_without(arch):
    pop = Population.from_factory(lambda: make_actor(11, 3), 5)
    critic = make_critic(11, 3, arch=arch)
    first = next(m for m in critic.modules() if isinstance(m, torch.nn.Linear))
    with torch.no_grad():
        first.weight[0, 0] = float("nan")
    states = torch.randn(300, 11)
    core = CriticFitness(critic, k=300, backend="core").evaluate(pop, states=states)
    kernels = CriticFitness(critic, k=300, chunk_size=128, backend="fast").evaluate(pop, states=states)
    assert core.isnan().all()
    assert kernels.isnan().all()
