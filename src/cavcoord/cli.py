"""Command line: ``cavcoord run | study | report | scenario show | scenario plot``.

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

from cavcoord.errors import UserError
from cavcoord.scenario import load_scenario, scenario_to_toml, with_policy, with_settings

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Coordinated CAVs in mixed traffic on Eclipse SUMO.",
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts carry units in brackets, e.g. [s], not markup
)
scenario_app = typer.Typer(no_args_is_help=True, help="Inspect scenarios.")
app.add_typer(scenario_app, name="scenario")

err = Console(stderr=True)

USER_ERRORS: tuple[type[Exception], ...] = (UserError,)


def _progress_bar(label: str, counter: str, quiet: bool = False) -> Progress:
    """A progress bar on stderr: label, bar, counter, time remaining."""
    return Progress(
        TextColumn(f"[bold]{label}"),
        BarColumn(),
        TextColumn(counter),
        TimeRemainingColumn(),
        console=err,
        transient=True,
        disable=quiet,
    )


def _fail(message: str) -> None:
    err.print(f"error: {message}", highlight=False, markup=False, soft_wrap=True)
    raise typer.Exit(code=2)


ScenarioOption = Annotated[
    str,
    typer.Option("--scenario", "-s", help="built-in scenario name or path of a TOML file"),
]
SetOption = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        metavar="SECTION.KEY=VALUE",
        help="change a scenario field, validated like the file (repeatable), e.g. "
        "--set coordination.crossing_speed_mps=15 --set vehicles.w99.cc1_s=1.2",
    ),
]
PolicyOption = Annotated[
    str | None,
    typer.Option(
        "--policy",
        help="coordination policy: full, or legacy (the rule before full coordination); "
        "default: the scenario's (coordination.policy)",
    ),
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
    from matplotlib.figure import Figure

    from cavcoord.network import build_network, load_corridor
    from cavcoord.plot import plot_corridor

    formats = Figure().canvas.get_supported_filetypes()
    if out.suffix.lstrip(".").lower() not in formats:
        _fail(
            f"--out {out}: a figure file ends in one of "
            f"{', '.join('.' + f for f in sorted(formats))}."
        )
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
    policy: PolicyOption = None,
    settings: SetOption = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress bar")] = False,
    gui: Annotated[
        bool,
        typer.Option(
            "--gui",
            help="watch the run in sumo-gui (through TraCI; same control, same outputs): "
            "vehicles coloured by what they do, zones drawn (docs/gui.md)",
        ),
    ] = False,
    gui_delay: Annotated[
        float,
        typer.Option(help="with --gui: sumo-gui's delay between steps [ms]; 100 is real time"),
    ] = 100.0,
    screenshot: Annotated[
        Path | None,
        typer.Option(help="with --gui: save sumo-gui's view at the end of the run as this PNG"),
    ] = None,
) -> None:
    """Simulate the corridor once and write a run directory (see the README's output contract)."""
    from cavcoord.simulation import RunConfig, run_to_directory, summary_lines

    view = backend = None
    try:
        if not gui and screenshot is not None:
            raise UserError("--screenshot is taken from sumo-gui's view: add --gui.")
        if gui_delay < 0:
            raise UserError(f"--gui-delay {gui_delay:g} must be zero or more milliseconds.")
        if gui:
            from cavcoord.gui import GuiView, check_display

            check_display()
        resolved = with_policy(with_settings(load_scenario(scenario), settings), policy)
        config = RunConfig(
            scenario=resolved,
            volume=volume,
            penetration_pct=penetration,
            seed=seed,
            duration_s=duration,
            record_interval_s=record_interval,
        )
        if gui:
            from cavcoord.backend import TraciBackend

            view = GuiView(delay_ms=gui_delay, screenshot=screenshot)
            backend = TraciBackend(gui=True, gui_options=view.sumo_options())
        if quiet:
            result = run_to_directory(config, out, backend=backend, gui=view)
        else:
            with _progress_bar("simulating", "{task.completed:.0f}/{task.total:.0f} s") as bar:
                task = bar.add_task("run", total=duration)

                def progress(now: float, total: float) -> None:
                    bar.update(task, completed=now)

                result = run_to_directory(config, out, progress=progress, backend=backend, gui=view)
    except USER_ERRORS as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        err.print("interrupted: nothing was written.")
        raise typer.Exit(code=130) from None
    finally:
        if view is not None:
            view.close()
    for line in summary_lines(result):
        typer.echo(line)
    typer.echo(f"wrote {out}")


def _split(option: str, text: str | None, convert=str) -> list | None:
    if text is None:
        return None
    items = [part.strip() for part in text.split(",") if part.strip()]
    try:
        return [convert(part) for part in items]
    except ValueError:
        _fail(f"{option} '{text}' must be a comma-separated list of numbers.")


@app.command("study")
def study(
    out: Annotated[Path, typer.Option("--out", "-o", help="study directory to write")],
    study_spec: Annotated[
        str | None,
        typer.Option("--study", help="built-in study name or TOML file [default: paper]"),
    ] = None,
    scenario: Annotated[
        str | None, typer.Option("--scenario", "-s", help="scenario name or TOML file")
    ] = None,
    volumes: Annotated[
        str | None, typer.Option(help="comma-separated volume levels, e.g. high,low")
    ] = None,
    penetrations: Annotated[
        str | None, typer.Option(help="comma-separated penetration rates [%], e.g. 0,50,100")
    ] = None,
    seeds: Annotated[int | None, typer.Option(help="number of seeds per grid point")] = None,
    first_seed: Annotated[int | None, typer.Option(help="the first seed")] = None,
    duration: Annotated[float | None, typer.Option(help="simulated time per run [s]")] = None,
    warmup: Annotated[
        float | None, typer.Option(help="warm-up left out of the metrics [s]")
    ] = None,
    record_interval: Annotated[
        float | None, typer.Option(help="trajectory sampling interval kept on disk [s]")
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            min=1, help="local worker processes [default: CPU count, at most one per run]"
        ),
    ] = None,
    dask: Annotated[
        str | None, typer.Option("--dask", help="address of a Dask scheduler to run on")
    ] = None,
    run_timeout: Annotated[
        float | None,
        typer.Option(
            help="wall time after which a run is stopped and recorded as failed [s] "
            "(run_timeout_s; may change on --resume)"
        ),
    ] = None,
    resume: Annotated[bool, typer.Option(help="finish a stopped study in --out")] = False,
    report: Annotated[bool, typer.Option(help="write the report at the end")] = True,
    policy: PolicyOption = None,
    settings: SetOption = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress bar")] = False,
) -> None:
    """Run a penetration study (every volume, rate and seed) and write its report."""
    import os

    from cavcoord.study import execute_study, prepare_study

    overrides = {
        "scenario": scenario,
        "volumes": _split("--volumes", volumes),
        "penetrations_pct": _split("--penetrations", penetrations, float),
        "seeds": seeds,
        "first_seed": first_seed,
        "duration_s": duration,
        "warmup_s": warmup,
        "record_interval_s": record_interval,
        "run_timeout_s": run_timeout,
    }
    if workers is not None and dask is not None:
        _fail(
            "--workers (a local pool) and --dask (a cluster) cannot be combined: give one of them."
        )
    try:
        store, resolved = prepare_study(out, study_spec, overrides, resume, policy, settings)
    except USER_ERRORS as exc:
        _fail(str(exc))
    total = len(resolved.grid())
    if not workers:
        workers = max(1, min(os.cpu_count() or 1, total))
    where = f"the Dask scheduler at {dask}" if dask else f"{workers} local worker(s)"
    err.print(f"study '{resolved.study.name}': {total} runs on {where}; writing {out}")
    with _progress_bar("runs", "{task.completed}/{task.total}", quiet) as bar:
        task = bar.add_task("runs", total=total)

        def started(done: int, total: int) -> None:
            bar.update(task, completed=done)
            if done:
                err.print(f"{done} of {total} runs already finished; running the rest")

        def finished(row: dict, done: int, total: int) -> None:
            bar.update(task, completed=done)
            if row["status"] != "ok":
                line = (
                    f"run {_variant_label(row)}{row['volume']} {row['penetration']:g} % "
                    f"seed {row['seed']} "
                    f"failed: {row['error']}"
                )
                bar.console.print(line, highlight=False, markup=False)

        try:
            manifest = execute_study(
                store,
                resolved,
                workers=workers,
                dask_address=dask,
                on_result=finished,
                on_start=started,
            )
        except USER_ERRORS as exc:
            _fail(str(exc))
        except KeyboardInterrupt:
            done = int((store.read_manifest()["status"] == "ok").sum())
            err.print(
                f"interrupted: {done} of {total} runs are finished and kept; "
                f"'cavcoord study --out {out} --resume' runs the rest."
            )
            raise typer.Exit(code=130) from None
    ok = int((manifest["status"] == "ok").sum())
    typer.echo(
        f"{ok} of {total} runs finished, {total - ok} failed; manifest {store.manifest_path}"
    )
    if report and ok:
        from cavcoord.report import write_report

        try:
            path = write_report(out)
        except USER_ERRORS as exc:
            _fail(str(exc))
        typer.echo(f"report {path}")
    if ok < total:
        raise typer.Exit(code=1)


@app.command("report")
def report_command(
    folder: Annotated[Path, typer.Argument(help="study directory")],
    markdown: Annotated[
        bool,
        typer.Option(
            "--markdown",
            help="also print the main tables (fuel economy, travel time, coverage) as Markdown",
        ),
    ] = False,
) -> None:
    """Write the tables, figures and report.html of a study directory."""
    from cavcoord.report import MARKDOWN_TABLES, write_report

    try:
        path = write_report(folder)
    except USER_ERRORS as exc:
        _fail(str(exc))
    if markdown:
        for name in MARKDOWN_TABLES:
            table = Path(folder) / "tables" / f"{name}.md"
            if table.is_file():
                typer.echo(table.read_text().replace("# ", "### ", 1))
    typer.echo(f"report {path}")


def _variant_label(row: dict) -> str:
    """'variant ' for a manifest row of a variant other than the default, else ''."""
    from cavcoord.study import DEFAULT_VARIANT

    variant = row.get("variant", DEFAULT_VARIANT)
    return "" if variant == DEFAULT_VARIANT else f"{variant} "


def os_error_sentence(exc: OSError) -> str:
    """One sentence for a file-system error that ends a command (a full disk, a file that
    cannot be written): what failed and where, and what to do."""
    what = exc.strerror or str(exc).splitlines()[-1].strip() or type(exc).__name__
    if exc.errno is not None and f"errno {exc.errno}" not in what.lower():
        what += f" (errno {exc.errno})"
    paths = [str(p) for p in (exc.filename, exc.filename2) if p]
    where = f" ({' -> '.join(paths)})" if paths else ""
    return (
        f"a file operation failed{where}: {what}; finished runs are kept "
        "(free space and rerun; a study finishes with --resume)."
    )


def main() -> None:
    """Console-script entry point: a file-system error (a full disk) is one sentence and exit
    code 1, not a traceback."""
    try:
        app()
    except OSError as exc:
        err.print(f"error: {os_error_sentence(exc)}", highlight=False, markup=False, soft_wrap=True)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
