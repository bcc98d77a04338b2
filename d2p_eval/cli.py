"""d2p-eval command line (this version: metrics over per-pair errors)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Annotated

import typer

from .metrics import maa_steps, pose_auc

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Score depth maps on D2P scenes by relative pose accuracy.")


@app.callback()
def main_callback() -> None:
    """d2p-eval."""


@app.command()
def maa(
    errors_csv: Annotated[Path, typer.Argument(help="CSV with a column of pose errors in degrees.")],
    column: Annotated[str, typer.Option(help="Name of the error column.")] = "pose_error_deg",
    threshold: Annotated[float, typer.Option(help="Threshold of the AUC in degrees.")] = 10.0,
) -> None:
    """Print both mAA definitions (continuous AUC as the paper reports, IMC step mean) for a CSV of errors."""
    try:
        with open(errors_csv, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
        values = [float(r[column]) if r[column] not in ("", "nan") else float("nan") for r in rows]
    except FileNotFoundError:
        typer.echo(f"error: {errors_csv}: no such file", err=True)
        raise typer.Exit(2) from None
    except (KeyError, ValueError) as exc:
        typer.echo(f"error: {errors_csv}: cannot read column {column!r} as numbers ({exc})", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"pairs: {len(values)}")
    typer.echo(f"mAA@{threshold:g} (continuous AUC, as the D2P paper reports): {pose_auc(values, threshold):.2f}")
    typer.echo(f"mAA@{int(threshold)} (IMC steps 1..{int(threshold)} deg): {maa_steps(values, int(threshold)):.2f}")


def main() -> None:
    app()
