"""``ibmvs bench``: speed, memory and accuracy of the depth estimation on a synthetic scene.

What is measured (see :func:`run_bench`):

* **Scene**: a synthetic ``room`` scene (ETH3D-like wide baselines, the paper's high-resolution
  setting) rendered at the benchmark resolution on the benchmark device by
  :func:`ibmvs.data.synthetic.generate_scene`. Source views and depth ranges come from the scene's
  sparse points through the same view selection as ``ibmvs reconstruct``
  (:mod:`ibmvs.view_selection`); when a view has fewer than ``S`` scored sources the rest are
  filled with the next views by score. The scene is kept on the CPU; each view's ``1 + S``
  images are copied to the device *before* its timed region.
* **Per-view time**: one call of :func:`ibmvs.model.estimate_depth` (FPN of the reference and
  its ``S`` sources from scratch, i.e. no feature cache, which is conservative; reference-only
  terms; ``T`` iterations), until the depth map is ready on the device. Timed with CUDA events
  on CUDA and ``time.perf_counter`` on the CPU; the median over ``repeats`` different reference
  views after ``warmup`` untimed views.
* **Peak memory** (CUDA): ``torch.cuda.max_memory_allocated`` after
  ``reset_peak_memory_stats`` at the start of each timed view, max over the views. It includes
  what is resident when the view starts: the weights and the view's ``1 + S`` input images
  (reported as ``resident_bytes``). On the CPU device memory is ``None``; the process's peak
  resident set size (``ru_maxrss``, over the whole process lifetime) is reported instead.
* **Stages**: one extra view under :mod:`torch.profiler`; per ``record_function`` range of the
  model the number of calls, the CPU time and (CUDA) the summed duration of the kernels launched
  inside it. ``dnet{l}`` ranges include ``sampling`` (the epipolar deformable convolution).
* **Fusion**: :func:`ibmvs.fusion.fuse_point_cloud` over the timed views' depth maps, each
  view's neighbours being the other timed views (its selected sources first); the defaults of
  :class:`~ibmvs.fusion.FusionConfig`, except that the number of agreeing views required is at
  most the number of other timed views (:func:`bench_fusion_config`).
* **Accuracy**: :func:`ibmvs.eval.depth.depth_metrics` of the timed views against the scene's
  GT, pooled over all their valid pixels, so that a fast but wrong configuration cannot hide.

Modules: :mod:`~ibmvs.bench.config` (:class:`BenchConfig`), :mod:`~ibmvs.bench.scene` (the
rendered scene and the network), :mod:`~ibmvs.bench.runner` (the timed, profiled and fused views
and the report), :mod:`~ibmvs.bench.timing`, :mod:`~ibmvs.bench.profiling`,
:mod:`~ibmvs.bench.report` (the table) and :mod:`~ibmvs.bench.floor`, the pieces of the *floor*
used by ``benchmarks/bench_depth.py``: :func:`count_view_work` (FLOPs and a per-layer traffic model
of one view), :func:`measure_device_rates` (matmul and copy rates of the card) and :func:`view_floor`.
"""
from ibmvs.bench.config import DTYPES, SCENE_KINDS, BenchConfig, parse_resolution
from ibmvs.bench.floor import count_view_work, measure_device_rates, view_floor
from ibmvs.bench.profiling import STAGES, stage_breakdown, top_operators
from ibmvs.bench.report import format_report
from ibmvs.bench.runner import (BenchRun, bench_fusion_config, depth_accuracy, resolve_levers, run_bench,
                                run_bench_detailed)
from ibmvs.bench.scene import BenchScene, load_bench_model, plan_synthetic_views, prepare_scene
from ibmvs.bench.timing import ViewTimer, device_info, release_memory

__all__ = [
    "DTYPES", "SCENE_KINDS", "STAGES", "BenchConfig", "BenchRun", "BenchScene", "ViewTimer", "bench_fusion_config",
    "count_view_work", "depth_accuracy", "device_info", "format_report", "load_bench_model", "measure_device_rates",
    "parse_resolution", "plan_synthetic_views", "prepare_scene", "release_memory", "resolve_levers", "run_bench",
    "run_bench_detailed", "stage_breakdown", "top_operators", "view_floor",
]
