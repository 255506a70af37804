"""Command line: ``cavcoord run | scenario show | scenario plot``.

Errors the user can fix (a bad scenario file, an out-of-range option, an occupied output
directory) are printed as one sentence on stderr with exit code 2, never as a traceback.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from cavcoord.network import NetworkError
from cavcoord.scenario import ScenarioError, load_scenario, scenario_to_toml

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Coordinated CAVs in mixed traffic on Eclipse SUMO.",
    pretty_exceptions_enable=False,
)
scenario_app = typer.Typer(no_args_is_help=True, help="Inspect scenarios.")
app.add_typer(scenario_app, name="scenario")

err = Console(stderr=True)

USER_ERRORS: tuple[type[Exception], ...] = (ScenarioError, NetworkError)


def _fail(message: str) -> None:
    err.print(f"error: {message}", highlight=False, markup=False, soft_wrap=True)
    raise typer.Exit(code=2)


ScenarioOption = Annotated[
    str,
    typer.Option("--scenario", "-s", help="built-in scenario name or path of a TOML file"),
]


@scenario_app.command("show")
def scenario_show(
    file: Annotated[str, typer.Argument(help="scenario name or TOML file")] = "mcity",
) -> None:
    """Print the resolved scenario (every field) as TOML that loads back to the same scenario."""
    try:
        scenario = load_scenario(file)
    except USER_ERRORS as exc:
        _fail(str(exc))
    sys.stdout.write(scenario_to_toml(scenario))


@scenario_app.command("plot")
def scenario_plot(
    file: Annotated[str, typer.Argument(help="scenario name or TOML file")] = "mcity",
    out: Annotated[Path, typer.Option("--out", "-o", help="PNG (or SVG) file to write")] = Path(
        "F1.png"
    ),
) -> None:
    """Draw the corridor map with its control and merging zones (figure F1)."""
    from cavcoord.network import build_network, load_corridor
    from cavcoord.plot import plot_corridor

    try:
        scenario = load_scenario(file)
        files = build_network(scenario)
        corridor = load_corridor(scenario, files)
    except USER_ERRORS as exc:
        _fail(str(exc))
    plot_corridor(scenario, files, corridor, out)
    err.print(f"wrote {out}")


@app.command("run")
def run(
    out: Annotated[Path, typer.Option("--out", "-o", help="run directory to write")],
    scenario: ScenarioOption = "mcity",
    volume: Annotated[str, typer.Option(help="volume level: high, medium or low")] = "high",
    penetration: Annotated[float, typer.Option(help="CAV penetration rate [%], 0-100")] = 0.0,
    seed: Annotated[int, typer.Option(help="random seed (demand and SUMO)")] = 1,
    duration: Annotated[float, typer.Option(help="simulated time [s]")] = 3600.0,
    record_interval: Annotated[
        float | None,
        typer.Option(help="trajectory sampling interval [s]; default: every step"),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress bar")] = False,
) -> None:
    """Simulate the corridor once and write a run directory (see the README's output contract)."""
    from cavcoord.simulation import RunConfig, RunError, run_to_directory, summary_lines

    try:
        resolved = load_scenario(scenario)
        config = RunConfig(
            scenario=resolved,
            volume=volume,
            penetration_pct=penetration,
            seed=seed,
            duration_s=duration,
            record_interval_s=record_interval,
        )
        if quiet:
            result = run_to_directory(config, out)
        else:
            with Progress(
                TextColumn("[bold]simulating"),
                BarColumn(),
                TextColumn("{task.completed:.0f}/{task.total:.0f} s"),
                TimeRemainingColumn(),
                console=err,
                transient=True,
            ) as bar:
                task = bar.add_task("run", total=duration)

                def progress(now: float, total: float) -> None:
                    bar.update(task, completed=now)

                result = run_to_directory(config, out, progress=progress)
    except (*USER_ERRORS, RunError) as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        err.print("interrupted: nothing was written.")
        raise typer.Exit(code=130) from None
    for line in summary_lines(result):
        typer.echo(line)
    typer.echo(f"wrote {out}")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
