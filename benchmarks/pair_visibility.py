"""How much of a training pair's reference the source sees: the case for ``--loss-pixels seen``.

    python benchmarks/pair_visibility.py [--scenes 12] [--size 320x240] [--seed 63] [--out FILE]

Renders the first ``--scenes`` training samples of each kind of the synthetic stream ``--seed``
as stage 2 draws them (one source view) and reports, per kind, the share of the reference's valid
GT pixels whose GT point that source sees (:func:`ibmvs.geometry.source_visibility`, 1 %
tolerance). Stage 2 with the paper's loss pixels trains the D-Net on all valid pixels, the hidden
ones included.
"""
from __future__ import annotations

import sys

import click

from ibmvs.data.datasets.synthetic_stream import synthetic_sample, synthetic_seed
from ibmvs.geometry import source_visibility
from ibmvs.io import atomic_write_text, strict_json


def seen_share(kind: str, scene_seed: int, width: int, height: int) -> float:
    s = synthetic_sample(kind, scene_seed, 1, width, height, src_depths=True)
    seen = source_visibility(*(s[k][None] for k in ("ref_depth", "src_depths", "ref_K", "src_K", "rel_R", "rel_t")))
    return float(seen.sum()) / max(int((s["ref_depth"] > 0).sum()), 1)


@click.command()
@click.option("--scenes", type=click.IntRange(min=1), default=12, show_default=True, help="Scenes per kind.")
@click.option("--size", default="320x240", show_default=True, help="WxH of the rendered views.")
@click.option("--seed", type=click.IntRange(min=0), default=63, show_default=True, help="Training stream seed.")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Also write the result as JSON.")
def main(scenes, size, seed, out):
    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise click.UsageError(f"--size: expected WxH, got {size!r}") from None
    result = {"size": [width, height], "seed": seed, "scenes": scenes, "kinds": {}}
    for kind in ("object", "room"):
        shares = [seen_share(kind, synthetic_seed(seed, i), width, height) for i in range(scenes)]
        result["kinds"][kind] = {"mean": sum(shares) / len(shares), "per_scene": [round(v, 4) for v in shares]}
        click.echo(f"{kind}: the source sees {100 * result['kinds'][kind]['mean']:.1f} % of the valid reference pixels "
                   f"(scenes: {', '.join(f'{100 * v:.0f}' for v in shares)})")
    if out:
        atomic_write_text(out, strict_json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
