"""The opt-in inference speed levers: CUDA-graph replay (policy on the CPU, replay on a GPU) and
``torch.compile`` of the networks (against the eager networks)."""
from __future__ import annotations

import pytest
import torch

from ibmvs.geometry import inverse_3x3, scale_intrinsics
from ibmvs.model import IBMVS, estimate_depth
from ibmvs.model.cuda_graph import InferGraphs, _Graph, signature
from ibmvs.model.network import repeat_per_source
from tests.test_model import rig_cameras, small_rig

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


# ------------------------------------------------------------------------ capture-safe helpers
def test_inverse_3x3_matches_float64_inverse():
    g = torch.Generator().manual_seed(0)
    M = torch.randn(64, 3, 3, generator=g, dtype=torch.float64) + 3 * torch.eye(3, dtype=torch.float64)
    assert torch.allclose(inverse_3x3(M) @ M, torch.eye(3, dtype=torch.float64).expand(64, 3, 3), atol=1e-12)
    K = torch.tensor([[800.0, 0.0, 320.0], [0.0, 790.0, 240.0], [0.0, 0.0, 1.0]])
    assert torch.allclose(inverse_3x3(K).double(), torch.linalg.inv(K.double()), rtol=1e-6, atol=1e-9)


def test_scale_intrinsics_equals_the_diagonal_product():
    K = torch.tensor([[[800.0, 0.5, 320.0], [0.0, 790.0, 240.0], [0.0, 0.0, 1.0]]] * 2)
    S = torch.diag(torch.tensor([0.25, 0.5, 1.0]))
    assert torch.equal(scale_intrinsics(K, 0.25, 0.5), S @ K)


def test_repeat_per_source_equals_repeat_interleave():
    x = torch.randn(3, 4, 5, 6)
    assert torch.equal(repeat_per_source(x, 3), x.repeat_interleave(3, 0))
    assert repeat_per_source(x, 1) is x


# ------------------------------------------------------------------------ graph policy (CPU)
class _FakeGraph:
    """Stands in for ``torch.cuda.CUDAGraph``: a replay runs ``fn`` on the static inputs into the static outputs."""

    def __init__(self, fn, inputs, outputs):
        self.fn, self.inputs, self.outputs = fn, inputs, outputs

    def replay(self):
        for out, new in zip(self.outputs, self.fn(*self.inputs)):
            out.copy_(new)


class _FakeGraphs(InferGraphs):
    """:class:`InferGraphs`' policy and replay with the capture replaced by :class:`_FakeGraph`;
    ``fail`` makes captures raise as a failed CUDA capture does."""

    def __init__(self, fail: bool = False):
        super().__init__()
        self.fail = fail

    def _capture(self, key, fn, inputs):
        if self.fail:
            raise RuntimeError("operation not permitted when stream is capturing\nmore")
        self.captures += 1
        static = [x.clone() for x in inputs]
        outputs = tuple(torch.full_like(y, float("nan")) for y in fn(*static))  # replay must fill them
        return _Graph(key, _FakeGraph(fn, static, outputs), static, outputs)


def test_graphs_capture_at_second_sight_and_keep_only_the_latest():
    calls = []

    def fn(a, b):
        calls.append(1)
        return (a + b, a * b)

    g = _FakeGraphs()
    x, y = torch.arange(4.0), torch.ones(4)
    r1 = g.run(fn, [x, y])
    assert g.captures == 0 and g.replays == 0  # first sight: eager
    r2 = g.run(fn, [x + 1, y])
    assert g.captures == 1 and g.replays == 1  # second sight: captured and replayed
    assert torch.equal(r1[0], x + y) and torch.equal(r2[0], x + 1 + y)
    r3 = g.run(fn, [x * 3, y * 2])  # same signature, new values: replayed from the static inputs
    assert g.replays == 2 and torch.equal(r3[1], x * 6) and torch.equal(r3[0], 3 * x + 2)
    # another shape: eager at first, captured at its second sight, replacing the first graph
    z = torch.zeros(5)
    g.run(fn, [z, z])
    assert g.captures == 1
    g.run(fn, [z, z])
    assert g.captures == 2 and list(g.graphs) == [None] and g.graphs[None].key == signature([z, z])
    g.run(fn, [x, y])  # the first signature's graph is gone: seen twice before, so captured again
    assert g.captures == 3
    # a different `extra` setting is a different signature
    g.run(fn, [x, y], extra=("other",))
    assert g.captures == 3
    g.clear()
    assert not g.graphs and not g.seen and g.captures == 3
    g.clear(counts=True)
    assert (g.captures, g.replays) == (0, 0)


def test_graphs_kept_per_slot_replay_the_passes_of_a_view_without_recapture():
    """A view in two passes (the coarse start) alternates two signatures: in one slot each pass is
    captured anew at every view; in a slot each (as IBMVS.infer keys them by span), both once."""
    small, large = [torch.ones(2), torch.ones(2)], [torch.ones(3), torch.ones(3)]
    fn = lambda a, b: (a + b,)  # noqa: E731
    one = _FakeGraphs()
    for _ in range(5):
        one.run(fn, small)
        one.run(fn, large)
    assert (one.captures, one.replays) == (8, 8)  # from the second view on, every pass recaptured
    g = _FakeGraphs()
    for _ in range(5):
        g.run(fn, small, slot=(0, 2))
        g.run(fn, large, slot=(2, 5))
    assert (g.captures, g.replays) == (2, 8)
    assert {s: e.key for s, e in g.graphs.items()} == {(0, 2): signature(small), (2, 5): signature(large)}
    third = [torch.ones(4), torch.ones(4)]
    g.run(fn, third, slot=(0, 2)), g.run(fn, third, slot=(0, 2))  # a new size replaces its slot's graph only
    assert {s: e.key for s, e in g.graphs.items()} == {(0, 2): signature(third), (2, 5): signature(large)}
    g.clear()
    assert not g.graphs


def test_graph_capture_failure_falls_back_to_eager_with_one_warning():
    g = _FakeGraphs(fail=True)
    g.run(lambda a: (a + 1,), [torch.ones(2)])
    with pytest.warns(UserWarning, match="CUDA graph capture failed.*not permitted when stream is capturing$"):
        out = g.run(lambda a: (a + 1,), [torch.ones(2)])
    assert torch.equal(out[0], torch.full((2,), 2.0)) and g.captures == 0
    out = g.run(lambda a: (a + 2,), [torch.ones(2)])  # no new attempt, no new warning
    assert torch.equal(out[0], torch.full((2,), 3.0))


def test_signature_sees_shapes_strides_dtypes_and_grad_mode():
    a = torch.zeros(2, 3)
    assert signature([a]) == signature([torch.ones(2, 3)])
    assert signature([a]) != signature([torch.zeros(3, 2)])
    assert signature([a]) != signature([torch.zeros(3, 2).t()])
    assert signature([a]) != signature([a.double()])
    with_grad = signature([a])
    with torch.no_grad():
        assert signature([a]) != with_grad


def test_cuda_graphs_setting_is_inert_on_the_cpu():
    torch.manual_seed(0)
    model = IBMVS().eval()
    K, ref, srcs = small_rig(2, 32, 48)
    args = (torch.rand(1, 3, 32, 48), torch.rand(1, 2, 3, 32, 48), rig_cameras(K, ref, srcs),
            torch.tensor([1.0]), torch.tensor([4.0]))
    plain = estimate_depth(model, *args, iterations=3)
    model.cuda_graphs = True
    for _ in range(2):
        out = estimate_depth(model, *args, iterations=3)
        assert torch.equal(out.depth, plain.depth)
    assert model._graphs.captures == 0 and not model._graphs.seen


# ------------------------------------------------------------------------ CUDA graphs on a GPU
@cuda
@pytest.mark.gpu
@pytest.mark.parametrize("dtype,coarse_start", [(torch.float32, ()), (torch.bfloat16, ()), (torch.float32, ((2, 2),))])
def test_cuda_graph_replay_equals_eager_views(dtype, coarse_start):
    torch.manual_seed(0)
    model = IBMVS().cuda().eval().to(memory_format=torch.channels_last)
    model.source_chunk = 2  # two chunks of the three sources: the chunk loop is captured too
    K, ref, srcs = small_rig(3, 64, 96)
    cams = rig_cameras(K, ref, srcs).to("cuda")
    views = [(torch.rand(1, 3, 64, 96, device="cuda"), torch.rand(1, 3, 3, 64, 96, device="cuda")) for _ in range(4)]
    dr = (torch.tensor([1.0], device="cuda"), torch.tensor([4.0], device="cuda"))
    torch.backends.cudnn.benchmark = False
    with torch.autocast("cuda", dtype=dtype, enabled=dtype != torch.float32):
        eager = [estimate_depth(model, r, s, cams, *dr, iterations=5, coarse_start=coarse_start) for r, s in views]
        model.cuda_graphs = True
        try:
            graphed = [estimate_depth(model, r, s, cams, *dr, iterations=5, coarse_start=coarse_start)
                       for r, s in views]
            passes = 1 + len(coarse_start)  # one graph per pass: each coarse span and the full-size rest, kept side by side
            assert model._graphs.captures == passes and model._graphs.replays == 3 * passes
        finally:
            model.cuda_graphs = False
            model._graphs.clear()
    for e, g in zip(eager, graphed):
        # the same kernels on the same values: equal up to atomics-free float reordering (none expected)
        assert torch.allclose(g.inv_depth, e.inv_depth, rtol=1e-6, atol=0), (g.inv_depth - e.inv_depth).abs().max()
        assert torch.allclose(g.confidence, e.confidence, rtol=1e-5, atol=1e-6)
    # the replayed outputs are copies: a later replay leaves earlier results alone
    assert not torch.equal(graphed[1].inv_depth, graphed[2].inv_depth)


# ------------------------------------------------------------------------ torch.compile (CPU)
def test_compiled_networks_match_eager_ones():
    pytest.importorskip("torch._inductor")
    from ibmvs.model.compile import compile_networks, compile_unavailable_reason

    if compile_unavailable_reason(torch.device("cpu")):
        pytest.skip(compile_unavailable_reason(torch.device("cpu")))
    torch.manual_seed(0)
    eager = IBMVS().eval()
    model = IBMVS().eval()
    model.load_state_dict(eager.state_dict())
    from torch._dynamo.utils import counters

    graphs_before = counters["stats"]["unique_graphs"]
    assert compile_networks(model) is None
    assert model.state_dict().keys() == eager.state_dict().keys()  # compiled in place: same weights, same keys
    # two pieces only (compiling everything takes minutes on two cores): the W-Net of the
    # half level (with its previous-level input) and the D-Net of the quarter level, whose
    # deformable convolutions stay eager between compiled parts
    with torch.inference_mode():
        e = torch.rand(2, 1, 16, 24)
        prev = torch.randn(2, eager.cfg.features[0] // 2, 8, 12)
        w_e, fo_e = eager.wnets[1](e, prev)
        w_c, fo_c = model.wnets[1](e, prev)
        assert torch.allclose(w_c, w_e, atol=1e-5, rtol=1e-5) and torch.allclose(fo_c, fo_e, atol=1e-5, rtol=1e-5)
        K, ref, srcs = small_rig(2, 32, 48)
        feats = eager.encode(torch.rand(3, 3, 32, 48))
        from ibmvs.model import Features

        cams = rig_cameras(K, ref, srcs)
        ctx = eager.prepare(Features([x[:1] for x in feats.levels]), Features([x[1:] for x in feats.levels]), cams)
        hyp = torch.full((2, 1, 32, 48), 0.5)
        from ibmvs.model.dnet import downscale_pyramid

        h = downscale_pyramid(hyp, 5)
        args = ([x for x in ctx.ref_terms[0]], ctx.src_pyramids[0], h[2:5], ctx.cams[2:5], None)
        m_e, f_e = eager.dnets[0](*args)
        m_c, f_c = model.dnets[0](*args)
    assert torch.allclose(m_c, m_e, atol=1e-5, rtol=1e-4) and torch.allclose(f_c, f_e, atol=1e-5, rtol=1e-4)
    # really compiled (errors would fall back to eager silently): the W-Net is one graph, the
    # D-Net several (split at its three eager deformable convolutions)
    assert counters["stats"]["unique_graphs"] - graphs_before >= 3
    assert not torch.equal(m_e, torch.full_like(m_e, 0.5))  # a real decision, not a constant


# ------------------------------------------------------------------------ the default GPU mode
def test_auto_dtype_and_compile_resolve_by_device():
    from ibmvs.bench import BenchConfig
    from ibmvs.bench.runner import resolve_defaults
    from ibmvs.model import default_dtype, use_compile
    from ibmvs.model.compile import compile_unavailable_reason

    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    assert default_dtype(cpu) == "float32" and default_dtype(gpu) == "bfloat16"
    assert use_compile(cpu) is False
    assert use_compile(gpu) is (compile_unavailable_reason(gpu) is None)
    cfg = BenchConfig()
    assert (cfg.dtype, cfg.compile) == ("auto", None)
    assert (resolve_defaults(cfg, cpu).dtype, resolve_defaults(cfg, cpu).compile) == ("float32", False)
    assert resolve_defaults(cfg, gpu).dtype == "bfloat16"
    explicit = BenchConfig(dtype="float32", compile=True)
    assert (resolve_defaults(explicit, gpu).dtype, resolve_defaults(explicit, cpu).compile) == ("float32", True)


def test_compile_networks_reports_why_it_cannot_and_compiles_nothing(monkeypatch):
    import ibmvs.model.compile as compile_mod

    model = IBMVS().eval()
    monkeypatch.setattr(compile_mod, "compile_unavailable_reason", lambda device: "no Triton here")
    assert compile_mod.compile_networks(model) == "no Triton here"
    assert all(m._compiled_call_impl is None for m in (model.fpn, *model.dnets, *model.wnets))
