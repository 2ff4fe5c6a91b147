"""The ``ibmvs`` command: a Click group whose subcommands live one per module in this package.

Bad input raises :class:`ibmvs.errors.IbmvsError`; here it becomes one line on stderr and exit
code 2 (``--debug`` shows the traceback instead).
"""
from __future__ import annotations

import importlib
import sys

import click

from ibmvs import __version__
from ibmvs.errors import IbmvsError

# name -> module in this package that defines ``command`` (a click.Command)
SUBCOMMANDS = {
    "inspect": "ibmvs_cli.inspect_cmd",
    "synth": "ibmvs_cli.synth_cmd",
    "reconstruct": "ibmvs_cli.reconstruct_cmd",
    "demo": "ibmvs_cli.demo_cmd",
    "train": "ibmvs_cli.train_cmd",
    "eval": "ibmvs_cli.eval_cmd",
    "bench": "ibmvs_cli.bench_cmd",
}


class LazyGroup(click.Group):
    """Imports a subcommand's module only when it is used (keeps ``ibmvs --help`` fast)."""

    def list_commands(self, ctx):
        return sorted(name for name, mod in SUBCOMMANDS.items() if importlib.util.find_spec(mod) is not None)

    def invoke(self, ctx):
        """Runs the subcommand; bad input (IbmvsError) becomes one line on stderr and exit code 2."""
        try:
            return super().invoke(ctx)
        except IbmvsError as exc:
            if (ctx.obj or {}).get("debug"):
                raise
            if not getattr(exc, "quiet", False):  # other ranks of a distributed run leave it to rank 0
                click.echo(f"error: {exc}", err=True)
            ctx.exit(2)

    def get_command(self, ctx, name):
        mod = SUBCOMMANDS.get(name)
        if mod is None or importlib.util.find_spec(mod) is None:
            return None
        return importlib.import_module(mod).command


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ibmvs")
@click.option("--debug", is_flag=True, help="Show full tracebacks instead of one-line errors.")
@click.pass_context
def cli(ctx, debug):
    """IB-MVS: dense multi-view stereo from a calibrated (COLMAP) photo collection."""
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    if ctx.invoked_subcommand is not None:  # not for --help: it would import torch
        from ibmvs.device import keep_freed_host_memory

        keep_freed_host_memory()  # CPU inference reuses its freed buffers instead of faulting them in again


def main(argv=None):
    """Console entry point: runs the group and turns IbmvsError into a one-line error."""
    debug = "--debug" in (sys.argv[1:] if argv is None else argv)
    try:
        rc = cli.main(args=argv, prog_name="ibmvs", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("Aborted.", err=True)
        sys.exit(130)
    except click.ClickException as exc:  # usage errors: Click's own message, exit 2
        exc.show()
        sys.exit(exc.exit_code)
    except IbmvsError as exc:
        if debug:
            raise
        if not getattr(exc, "quiet", False):
            click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
