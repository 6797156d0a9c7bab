"""``hks``: the command line of hks-service.

Local analysis needs no server (``hks analyze``); everything else talks to one
(``--server``, env ``HKS_SERVER``; API key ``--api-key``, env ``HKS_API_KEY``,
sent as ``X-API-Key``).  Results go to stdout (``--json`` for machines),
progress and errors to stderr; an error is one line, ``hks: error: ...``.
"""

from __future__ import annotations

import json
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from api_schemas.jobs import Job
from api_schemas.params import AnalysisParams

from . import errors as E
from .client import API_KEY_ENV, DEFAULT_SERVER, HKSClient

F = TypeVar("F", bound=Callable[..., Any])

EXIT_CODES_HELP = f"""
\b
Exit codes:
  {E.EXIT_OK}   success
  {E.EXIT_ERROR}   unexpected error
  {E.EXIT_USAGE}   bad command line
  {E.EXIT_UNREACHABLE}   no answer from the server
  {E.EXIT_NOT_FOUND}   unknown cloud or job, or an endpoint the server lacks
  {E.EXIT_JOB_FAILED}   the job failed or was canceled
  {E.EXIT_TIMEOUT}   waiting timed out (--timeout)
  {E.EXIT_BAD_INPUT}   the file or the parameters were refused (400/413/415/422),
      or the local file is missing or unreadable
  {E.EXIT_AUTH}   missing or wrong API key (401/403)
  {E.EXIT_NOT_READY}   the result is not ready yet (409)
  {E.EXIT_SERVER}  the server failed or is overloaded (5xx, 429): try again
"""


class _Group(click.Group):
    """Turns the client's errors, and click's usage errors, into one line on stderr
    (``hks: error: ...``) and their exit code."""

    def main(
        self,
        args: Any = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        **extra: Any,
    ) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.UsageError as e:
            where = e.ctx.command_path if e.ctx is not None else "hks"
            click.echo(
                f"hks: error: {e.format_message().rstrip('.')} (see '{where} --help')", err=True
            )
            sys.exit(e.exit_code)
        except click.ClickException as e:
            click.echo(f"hks: error: {e.format_message()}", err=True)
            sys.exit(e.exit_code)
        except click.Abort:
            click.echo("hks: error: aborted", err=True)
            sys.exit(E.EXIT_ERROR)
        sys.exit(rv if isinstance(rv, int) else E.EXIT_OK)

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except E.HKSClientError as e:
            _fail(ctx, e.message, e.exit_code)
        except _LocalInputError as e:
            _fail(ctx, str(e), E.EXIT_BAD_INPUT)


class _LocalInputError(Exception):
    pass


def _readable(file: Path) -> Path:
    """The local file to read, or exit 7 (the table's "unreadable local file")."""
    if not file.is_file():
        why = "is a directory" if file.is_dir() else "no such file"
        raise _LocalInputError(f"{file}: {why}")
    try:
        with open(file, "rb"):
            pass
    except OSError as e:
        raise _LocalInputError(f"{file}: {e.strerror or e}") from None
    return file


_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029\u202a-\u202e\u2066-\u2069]")


def _safe(text: str) -> str:
    """Text from the server as one inert line: control characters escaped (a cloud's
    name is another station's input, and must not drive this terminal)."""
    return _CONTROL.sub(lambda m: m.group(0).encode("unicode_escape").decode("ascii"), text)


def _fail(ctx: click.Context, message: str, code: int) -> None:
    click.echo(f"hks: error: {_safe(message)}", err=True)
    ctx.exit(code)


def _server_options(f: F) -> F:
    f = click.option(
        "--api-key",
        envvar=API_KEY_ENV,
        default=None,
        help=f"API key, sent as X-API-Key [env {API_KEY_ENV}].",
    )(f)
    f = click.option(
        "--server",
        envvar="HKS_SERVER",
        default=DEFAULT_SERVER,
        show_default=True,
        help="Base URL of the service [env HKS_SERVER].",
    )(f)
    return f


def _json_option(f: F) -> F:
    return click.option("--json", "as_json", is_flag=True, help="Print JSON.")(f)


def _client(server: str, api_key: str | None) -> HKSClient:
    return HKSClient(server, api_key=api_key)


def _params(
    params_json: str | None, eigenpairs: int | None, scales: int | None, max_points: int | None
) -> AnalysisParams:
    raw: dict[str, Any] = {}
    if params_json:
        try:
            loaded = json.loads(params_json)
        except json.JSONDecodeError as e:
            raise click.BadParameter(f"not JSON: {e}", param_hint="--params") from None
        if not isinstance(loaded, dict):
            raise click.BadParameter("must be a JSON object", param_hint="--params")
        raw.update(loaded)
    for k, v in (("n_eigenpairs", eigenpairs), ("n_scales", scales), ("max_points", max_points)):
        if v is not None:
            raw[k] = v
    try:
        return AnalysisParams(**raw)
    except ValueError as e:
        first = str(e).splitlines()
        msg = "; ".join(s.strip() for s in first[1:3]) if len(first) > 1 else str(e)
        raise click.BadParameter(msg, param_hint="--params") from None


def _analysis_options(f: F) -> F:
    f = click.option("--max-points", type=click.IntRange(30), help="Upper bound on points kept.")(f)
    f = click.option("--scales", type=click.IntRange(1, 1000), help="Number of HKS times.")(f)
    f = click.option("--eigenpairs", type=click.IntRange(2, 500), help="Eigenpairs computed.")(f)
    f = click.option(
        "--params",
        "params_json",
        metavar="JSON",
        help='Analysis parameters as JSON, e.g. \'{"method": "spcl"}\'.',
    )(f)
    return f


@click.group(cls=_Group, epilog=EXIT_CODES_HELP, context_settings={"max_content_width": 100})
@click.version_option(package_name="hks-service", prog_name="hks")
def cli() -> None:
    """Heat Kernel Signatures of point clouds: locally, or through an hks-service server."""


# --------------------------------------------------------------------------- local


@cli.command(epilog=EXIT_CODES_HELP)
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Write the results here (.npz; default: FILE with .npz).",
)
@_analysis_options
@_json_option
def analyze(
    file: Path,
    output: Path | None,
    params_json: str | None,
    eigenpairs: int | None,
    scales: int | None,
    max_points: int | None,
    as_json: bool,
) -> None:
    """Analyse FILE here, without a server, and save the results as .npz.

    \b
    The .npz holds: points (n, 3; the file's coordinates), input_index (n,),
    eigenvalues (k,), times (T,), signature (n, T).
    Formats: PLY, PCD, XYZ/PTS/TXT/CSV, NPY, and LAS/LAZ/E57 with the
    `scanners` extra.
    """
    import numpy as np

    from hks import pipeline
    from hks.errors import HKSError

    _readable(file)
    p = _params(params_json, eigenpairs, scales, max_points)
    d = p.model_dump()
    d["times"] = tuple(d["times"]) if d["times"] is not None else None
    core = pipeline.AnalysisParams(**d)
    out = output or file.with_suffix(".npz")
    t0 = time.perf_counter()
    with _Stage(enabled=not as_json) as bar:
        try:
            r = pipeline.analyze_file(str(file), core, progress=bar.update)
        except HKSError as e:
            raise _LocalInputError(f"{file}: {e.detail}") from None
    np.savez_compressed(
        out,
        points=r.cloud.points + r.cloud.offset,
        input_index=r.cloud.input_index,
        eigenvalues=r.eigenvalues,
        times=r.times,
        signature=r.signature,
    )
    warns: list[str] = [str(w) for w in r.diagnostics.get("warnings", [])]
    info: dict[str, Any] = {
        "output": str(out),
        "n_points_input": int(r.cloud.n_input),
        "n_points": int(r.cloud.points.shape[0]),
        "n_times": len(r.times),
        "seconds": round(time.perf_counter() - t0, 3),
        "warnings": warns,
    }
    if as_json:
        click.echo(json.dumps(info))
    else:
        click.echo(
            f"{out}: {info['n_points']} points (of {info['n_points_input']}), "
            f"{info['n_times']} times, {info['seconds']} s"
        )
        for w in warns:
            click.echo(f"warning: {w}", err=True)


class _Stage:
    """Progress on stderr fed by (stage, fraction) reports: a bar on a terminal,
    else one line per stage (for logs of scanning stations)."""

    def __init__(self, *, enabled: bool = True) -> None:
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.bar: Any = None
        self.done = 0
        self.last: str | None = None

    def __enter__(self) -> _Stage:
        if self.enabled and self.tty:
            self.bar = click.progressbar(
                length=1000, label="queued".ljust(10), file=sys.stderr, show_eta=False, width=30
            ).__enter__()
        return self

    def update(self, stage: str | None, fraction: float) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            if stage != self.last:
                click.echo(f"{stage or '-'} {fraction:.0%}", err=True)
                self.last = stage
            return
        self.bar.label = (stage or "").ljust(10)
        step = round(1000 * max(0.0, min(1.0, fraction))) - self.done
        if step > 0:
            self.done += step
        self.bar.update(max(step, 0))

    def job(self, job: Job) -> None:
        label = job.stage if job.status.value == "running" else job.status.value
        self.update(label, job.progress)

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.__exit__(*exc)


# --------------------------------------------------------------------------- server


@cli.command(epilog=EXIT_CODES_HELP)
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@_server_options
@click.option("--name", help="Name of the cloud (default: none).")
@_analysis_options
@click.option("--idempotency-key", help="Retry-safe key: the same key never uploads twice.")
@click.option("--wait", is_flag=True, help="Follow the job until it ends (progress on stderr).")
@click.option(
    "--timeout",
    type=click.FloatRange(0),
    default=3600.0,
    show_default=True,
    help="With --wait: give up after this many seconds (exit 6).",
)
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
@_json_option
def submit(
    file: Path,
    server: str,
    api_key: str | None,
    name: str | None,
    params_json: str | None,
    eigenpairs: int | None,
    scales: int | None,
    max_points: int | None,
    idempotency_key: str | None,
    wait: bool,
    timeout: float,
    quiet: bool,
    as_json: bool,
) -> None:
    """Upload FILE to the server for analysis; prints the cloud id.

    With --wait, follows the job with a progress bar (stage and progress) and
    exits 0 only when it succeeded.
    """
    _readable(file)
    p = _params(params_json, eigenpairs, scales, max_points)
    with _client(server, api_key) as c:
        created = c.upload(file, name=name, params=p, idempotency_key=idempotency_key)
        job: Job | None = None
        if wait:
            with _Stage(enabled=not (quiet or as_json)) as bar:
                job = c.wait(created.job_id, timeout=timeout, poll=0.5, on_progress=bar.job)
    if as_json:
        out: dict[str, Any] = created.model_dump(mode="json")
        if job is not None:
            out["job"] = job.model_dump(mode="json")
        click.echo(json.dumps(out))
    else:
        click.echo(created.cloud_id)


def _status_line(job: Job) -> str:
    """``running eigensolve 25%``, ``queued 0%``, ``succeeded 100%``,
    ``failed in reading: too_few_points: ...``."""
    status = job.status.value
    if status == "running":
        return f"running {job.stage or '-'} {job.progress:.0%}"
    if status == "failed":
        where = f" in {job.stage}" if job.stage else ""
        err = f": {job.error.code}: {_safe(job.error.detail)}" if job.error else ""
        return f"failed{where}{err}"
    if status == "canceled":
        return f"canceled at {job.progress:.0%}"
    return f"{status} {job.progress:.0%}"


@cli.command(epilog=EXIT_CODES_HELP)
@click.argument("job_id")
@_server_options
@_json_option
def status(job_id: str, server: str, api_key: str | None, as_json: bool) -> None:
    """Show a job: status, stage, progress (exit 5 if it failed)."""
    with _client(server, api_key) as c:
        job = c.job(job_id)
    if as_json:
        click.echo(job.model_dump_json())
    else:
        click.echo(f"{job.job_id} {_status_line(job)}")
    if job.status.value in ("failed", "canceled"):
        sys.exit(E.EXIT_JOB_FAILED)


@cli.command(epilog=EXIT_CODES_HELP)
@click.argument("cloud_id")
@_server_options
@click.option("--scale", type=click.IntRange(0), help="Scale index (default: the middle one).")
@click.option("--t", "t", type=click.FloatRange(0, min_open=True), help="Time (nearest scale).")
@click.option(
    "--kind",
    type=click.Choice(["one_ring", "persistent"]),
    default="one_ring",
    show_default=True,
)
@click.option("--limit", type=click.IntRange(1, 10000), default=20, show_default=True)
@_json_option
def maxima(
    cloud_id: str,
    server: str,
    api_key: str | None,
    scale: int | None,
    t: float | None,
    kind: str,
    limit: int,
    as_json: bool,
) -> None:
    """Largest HKS maxima of a cloud at one scale (a table, or --json)."""
    with _client(server, api_key) as c:
        m = c.maxima(cloud_id, scale=scale, t=t, kind=kind, limit=limit)
    if as_json:
        click.echo(m.model_dump_json())
        return
    click.echo(f"# t={m.t:.6g} scale={m.scale} kind={m.kind.value}")
    click.echo("point_index\tinput_index\tx\ty\tz\tvalue\tpersistence")
    for x in m.maxima:
        pers = "" if x.persistence is None else f"{x.persistence:.6g}"
        xyz = "\t".join(f"{v:.6f}" for v in x.xyz)
        click.echo(f"{x.point_index}\t{x.input_index}\t{xyz}\t{x.value:.6g}\t{pers}")


@cli.command(epilog=EXIT_CODES_HELP)
@click.argument("cloud_id")
@_server_options
@click.option("--limit", type=click.IntRange(1, 1000), default=10, show_default=True)
@click.option(
    "--mode",
    type=click.Choice(["global", "partial"]),
    help="Global descriptor, or partial matching (a partial scan against whole parts).",
)
@_json_option
def similar(
    cloud_id: str, server: str, api_key: str | None, limit: int, mode: str | None, as_json: bool
) -> None:
    """Stored clouds most similar to CLOUD_ID, nearest first."""
    with _client(server, api_key) as c:
        s = c.similar(cloud_id, limit=limit, mode=mode)
    if as_json:
        click.echo(s.model_dump_json())
        return
    click.echo("cloud_id\tdistance\tname")
    for r in s.results:
        click.echo(f"{r.cloud_id}\t{r.distance:.6g}\t{_safe(r.name or '')}")


@cli.command(epilog=EXIT_CODES_HELP)
@click.argument("cloud_id")
@_server_options
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    help="PNG file to write (default: CLOUD_ID.png; '-' for stdout).",
)
@click.option("--t", "t", type=click.FloatRange(0, min_open=True), help="Time (nearest scale).")
@click.option("--scale", type=click.IntRange(0), help="Scale index (default: the middle one).")
@click.option("--maxima/--no-maxima", default=True, show_default=True, help="Ring the maxima.")
@click.option("--azimuth", type=float, help="View azimuth, degrees about +z (default 35).")
@click.option("--elevation", type=float, help="View elevation, degrees (default 25).")
@click.option("--width", type=click.IntRange(16, 2048), default=640, show_default=True)
@click.option("--height", type=click.IntRange(16, 2048), default=480, show_default=True)
def render(
    cloud_id: str,
    server: str,
    api_key: str | None,
    output: Path | None,
    t: float | None,
    scale: int | None,
    maxima: bool,
    azimuth: float | None,
    elevation: float | None,
    width: int,
    height: int,
) -> None:
    """Write the server's picture of a cloud coloured by HKS (render.png) to a file."""
    with _client(server, api_key) as c:
        png = c.render_png(
            cloud_id,
            t=t,
            scale=scale,
            maxima=maxima,
            azimuth=azimuth,
            elevation=elevation,
            width=width,
            height=height,
        )
    if output is not None and str(output) == "-":
        sys.stdout.buffer.write(png)
        return
    out = output or Path(f"{cloud_id}.png")
    out.write_bytes(png)
    click.echo(str(out))


@cli.command(epilog=EXIT_CODES_HELP)
@click.argument("scan")
@click.argument("reference")
@_server_options
@click.option(
    "--tolerance",
    type=click.FloatRange(0, min_open=True),
    help="Deviation allowed, in the uploads' units (default: 0.5 % of the reference's "
    "bounding-box diagonal).",
)
@click.option("--regions", type=click.IntRange(0, 1000), default=10, show_default=True)
@click.option(
    "--picture",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Also write the deviation map (render.png?compare=) to this PNG.",
)
@_json_option
def compare(
    scan: str,
    reference: str,
    server: str,
    api_key: str | None,
    tolerance: float | None,
    regions: int,
    picture: Path | None,
    as_json: bool,
) -> None:
    """Inspect SCAN against the REFERENCE part: register it, then the deviation of
    every scan point (RMS, p95, max, within tolerance) and the regions out of
    tolerance, largest first (a table, or --json)."""
    with _client(server, api_key) as c:
        r = c.compare(scan, reference, tolerance=tolerance, max_regions=regions)
        if picture is not None:
            picture.write_bytes(c.render_png(scan, compare=reference))
    if as_json:
        click.echo(r.model_dump_json())
        return
    reg = r.registration
    click.echo(
        f"# {r.reference_kind.value} reference, pose by {reg.source.value}, "
        f"residual {reg.residual:.4g}, tolerance {r.tolerance:.4g}"
    )
    click.echo(
        f"# points {r.n_points} rms {r.rms:.4g} mean {r.mean:.4g} p95 {r.p95:.4g} "
        f"max {r.max:.4g} within {r.within_tolerance:.2%} regions {r.n_regions}"
    )
    click.echo("x\ty\tz\tpoints\tarea\tmean_deviation\tmax_deviation")
    for g in r.regions:
        x, y, z = g.centre
        click.echo(
            f"{x:.6g}\t{y:.6g}\t{z:.6g}\t{g.n_points}\t{g.area:.4g}"
            f"\t{g.mean_deviation:.4g}\t{g.max_deviation:.4g}"
        )


def main() -> None:
    cli(prog_name="hks")


if __name__ == "__main__":
    main()
