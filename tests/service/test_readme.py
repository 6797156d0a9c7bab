"""The README's walkthrough, run as written against a live system, so it cannot drift.

The bash blocks of README.md marked ``<!-- readme-test: NAME -->`` are split into
steps (a command, with its continuation lines or a whole ``for ... done``) and the
output shown after each (the ``# ...`` lines right under it; a blank line ends
them, so comments that describe the next command are not outputs).  Every step
runs, in one bash so that ``C=...`` and ``export`` carry over, in a scratch
directory (with ``.venv`` linked to the repository's) against a live
``python -m service.run`` (a private Redis, two workers, the API on a free port,
DATA_DIR in tmp), as ``make run`` starts it.  Substituted: the server URL, and
the placeholder ids (``cld_01a26ec3...`` = the walkthrough's cube; ``job_...``
and ``cld_...`` alone = a cloud uploaded for the delete commands).  Like a user
who polls, the test waits for the queued work to end before a step that reads
results.

Checked: every step exits 0; no answer is a problem+json unless the README shows
one; shown text lines are found in the output (``...`` matches anything);
shown JSON is a pattern for every JSON line printed: the keys shown must be
there, nested alike, and values equal (numbers to 1 %), except the keys that
vary run to run (times, progress, ids, the exact maximum among the cube's
equal corners).
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"
BLOCKS = ("walkthrough", "analysis", "labels", "cli")
#: values that differ from run to run; only their presence is checked
VOLATILE = frozenset(
    {
        "status",
        "stage",
        "progress",
        "attempts",
        "created_at",
        "started_at",
        "finished_at",
        "worker",
        "error",
        "point_index",
        "input_index",
        "xyz",
        "value",
        "distance",
        "coords",
    }
)
ANY = "\x00any"
_ID_PREFIX = re.compile(r"\b(cld|job)_[0-9a-f]*\.\.\.")


@dataclass
class Step:
    command: str
    shown: list[str] = field(default_factory=list)


def readme_blocks(text: str) -> dict[str, list[Step]]:
    """The marked bash blocks of the README, as steps."""
    out: dict[str, list[Step]] = {}
    for m in re.finditer(r"<!-- readme-test: (\w+) -->\s*```bash\n(.*?)```", text, re.S):
        out[m.group(1)] = _steps(m.group(2).splitlines())
    return out


def _steps(lines: list[str]) -> list[Step]:
    steps: list[Step] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        if not line.strip():
            i += 1
            continue
        if line.lstrip().startswith("#"):
            # an output right under the previous command, else a description
            if steps and i > 0 and lines[i - 1].strip() and _under_command(lines, i, steps):
                steps[-1].shown.append(line.lstrip()[2:] if line.lstrip() != "#" else "")
            i += 1
            continue
        cmd = [line]
        compound = re.match(r"\s*(for|while|if)\b", line)
        while i + 1 < len(lines) and (
            cmd[-1].rstrip().endswith("\\")
            or (compound and not re.match(r"\s*(done|fi)\b", cmd[-1]))
        ):
            i += 1
            cmd.append(lines[i])
        steps.append(Step("\n".join(cmd)))
        i += 1
    return steps


def _under_command(lines: list[str], i: int, steps: list[Step]) -> bool:
    """A comment line belongs to the last step's output when no blank line separates them."""
    j = i - 1
    while j >= 0 and lines[j].lstrip().startswith("#"):
        j -= 1
    return j >= 0 and bool(lines[j].strip()) and bool(steps)


# ---------------------------------------------------------------------- patterns


def json_pattern(text: str) -> Any:
    """Shown JSON with the README's elisions: ``[...]`` and ``:...`` any value,
    ``, ...`` more items or keys; strings with ``...`` match by prefix."""
    text = text.split("   <-", 1)[0].strip()
    out: list[str] = []
    i, in_str = 0, False
    while i < len(text):
        c = text[i]
        if in_str:
            out.append(c)
            if c == "\\":
                out.append(text[i + 1])
                i += 1
            elif c == '"':
                in_str = False
        elif c == '"':
            in_str = True
            out.append(c)
        elif text.startswith("...", i):
            prev = "".join(out).rstrip()
            if prev.endswith(","):
                out[:] = [prev[:-1]]
            else:
                out.append(json.dumps(ANY))
            i += 3
            continue
        else:
            out.append(c)
        i += 1
    return json.loads("".join(out))


def matches(pattern: Any, actual: Any, where: str = "$") -> list[str]:
    """Where ``actual`` differs from the shown ``pattern`` (empty: it matches)."""
    if pattern == ANY:
        return []
    if isinstance(pattern, dict):
        if not isinstance(actual, dict):
            return [f"{where}: expected an object, got {actual!r:.80}"]
        bad: list[str] = []
        for k, v in pattern.items():
            if k not in actual:
                bad.append(f"{where}.{k}: missing")
            elif k not in VOLATILE:
                bad += matches(v, actual[k], f"{where}.{k}")
        return bad
    if isinstance(pattern, list):
        if pattern in ([], [ANY]):  # "[]" shown is empty; "[...]" any list
            ok = isinstance(actual, list) and (pattern or not actual)
            return [] if ok else [f"{where}: expected {pattern!r}, got {actual!r:.80}"]
        if not isinstance(actual, list) or len(actual) < len(pattern):
            return [f"{where}: expected a list of >= {len(pattern)}, got {actual!r:.80}"]
        return [
            e
            for n, (p, a) in enumerate(zip(pattern, actual[: len(pattern)], strict=True))
            for e in matches(p, a, f"{where}[{n}]")
        ]
    if isinstance(pattern, str) and "..." in pattern:
        head = pattern.split("...", 1)[0]
        ok = isinstance(actual, str) and actual.startswith(head)
        return [] if ok else [f"{where}: expected {pattern!r}, got {actual!r:.80}"]
    if isinstance(pattern, bool) or pattern is None or isinstance(pattern, str):
        return [] if pattern == actual else [f"{where}: expected {pattern!r}, got {actual!r:.80}"]
    ok = isinstance(actual, int | float) and math.isclose(
        pattern, actual, rel_tol=1e-2, abs_tol=1e-9
    )
    return [] if ok else [f"{where}: expected {pattern!r}, got {actual!r:.80}"]


def check_output(step: Step, stdout: str) -> list[str]:
    problems: list[str] = []
    printed = [json.loads(s) for s in stdout.splitlines() if _is_json(s)]
    for body in printed:
        if isinstance(body, dict) and isinstance(body.get("status"), int) and body["status"] >= 400:
            problems.append(f"an error answer: {body}")
    shown = [_ID_PREFIX.sub(r"\1_...", s) for s in step.shown]
    text, json_lines = [], []
    for s in shown:
        if s.startswith("{") or (json_lines and s.startswith(" ")):
            json_lines.append(s)
        else:
            text.append(s)
    if json_lines:
        pattern = json_pattern(" ".join(json_lines))
        if not printed:
            problems.append(f"no JSON printed; expected {' '.join(json_lines)[:200]}")
        for body in printed:
            problems += matches(pattern, body)
    flat = [" ".join(line.split()) for line in stdout.splitlines()]
    for s in text:
        rx = re.compile(".*".join(re.escape(part) for part in " ".join(s.split()).split("...")))
        if not any(rx.fullmatch(line) for line in flat):
            problems.append(f"no output line like {s!r}")
    return problems


def _is_json(s: str) -> bool:
    s = s.strip()
    if not s.startswith("{"):
        return False
    try:
        json.loads(s)
    except ValueError:
        return False
    return True


# ---------------------------------------------------------------------- the system


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``python -m service.run`` as ``make run`` starts it: private Redis, workers, API."""
    root = tmp_path_factory.mktemp("readme-live")
    port = _free_port()
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("REDIS_URL", "API_KEYS", "API_KEYS_FILE", "REQUIRE_API_KEYS")
    }
    env.update(
        DATA_DIR=str(root / "var"),
        PORT=str(port),
        HOST="127.0.0.1",
        WORKERS="2",
        LOG_LEVEL="warning",
        PYTHONPATH=str(REPO),
    )
    log = open(root / "run.log", "wb")  # noqa: SIM115 (closed below)
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.run"],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                pytest.fail(f"service.run exited: {(root / 'run.log').read_text()[-2000:]}")
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                pytest.fail("service.run did not get ready in 60 s")
            time.sleep(0.3)
        yield url
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()


class Shell:
    """One bash for a whole walkthrough: variables and ``export`` carry over."""

    def __init__(self, cwd: Path, env: dict[str, str]) -> None:
        self.cwd = cwd
        self.err = cwd / ".step-stderr"
        self.proc = subprocess.Popen(
            ["bash", "--noprofile", "--norc"],
            cwd=cwd,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )

    def run(self, command: str, timeout: float = 600) -> tuple[int, str, str]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        marker = f"@@step-{time.monotonic_ns()}@@"
        self.proc.stdin.write(f"{{\n{command}\n}} 2>{self.err}\nprintf '\\n{marker} %s\\n' $?\n")
        self.proc.stdin.flush()
        out: list[str] = []
        deadline = time.monotonic() + timeout
        for line in self.proc.stdout:
            if line.startswith(marker):
                return int(line.split()[1]), "".join(out).rstrip("\n"), self.err.read_text()
            out.append(line)
            if time.monotonic() > deadline:
                break
        raise AssertionError(f"step did not finish: {command}\n{''.join(out)[-2000:]}")

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        self.proc.wait(10)
        if self.proc.stdout is not None:  # closed here, not by the GC (a ResourceWarning)
            self.proc.stdout.close()


def wait_idle(url: str, timeout: float = 240) -> None:
    """Until no job is queued or running (a user polls; the README says so)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        page = httpx.get(f"{url}/v1/clouds", params={"limit": 500}, timeout=10).json()
        if all(c["status"] not in ("queued", "running") for c in page["data"]):
            return
        time.sleep(0.3)
    raise AssertionError("jobs still queued or running")


def test_readme_walkthrough_runs_as_written(live: str, tmp_path: Path) -> None:
    from hks.io import write_ply
    from synthetic import shapes

    blocks = readme_blocks(README.read_text())
    assert set(BLOCKS) <= set(blocks), f"README lacks marked blocks: {set(BLOCKS) - set(blocks)}"
    work = tmp_path / "walk"
    work.mkdir()
    (work / ".venv").symlink_to(REPO / ".venv")
    # the CLI block's `part.ply`: any cloud (a small box, far from the origin)
    write_ply(work / "part.ply", shapes.cube(3000, seed=4) + np.array([500.0, 20.0, -3.0]))
    env = {
        **os.environ,
        "PATH": f"{REPO / '.venv' / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}",
        "PYTHONPATH": str(REPO),
    }
    env.pop("HKS_SERVER", None)
    env.pop("HKS_API_KEY", None)
    sh = Shell(work, env)
    ids: dict[str, str] = {}
    failures: list[str] = []
    try:
        for name in BLOCKS:
            for step in blocks[name]:
                cmd = step.command.replace("http://127.0.0.1:8000", live)
                if "cld_01a26ec3..." in cmd or "job_01a26ec3..." in cmd:
                    cmd = cmd.replace("cld_01a26ec3...", ids["cloud"])
                    cmd = cmd.replace("job_01a26ec3...", ids["job"])
                if re.search(r"\b(cld|job)_\.\.\.", cmd):  # the delete commands
                    if "throwaway" not in ids:
                        r = httpx.post(
                            f"{live}/v1/clouds",
                            files={"file": ("t.ply", (work / "part.ply").read_bytes())},
                            data={"params": json.dumps({"n_eigenpairs": 300})},
                        )
                        ids["throwaway"], ids["throwaway_job"] = (
                            r.json()["cloud_id"],
                            r.json()["job_id"],
                        )
                    cmd = cmd.replace("job_...", ids["throwaway_job"])
                    cmd = cmd.replace("cld_...", ids["throwaway"])
                cmd = cmd.replace("cld_scan...", ids.get("cloud", "")).replace(
                    "cld_model...", ids.get("cloud", "")
                )
                uploads = "-F file=" in cmd or "hks submit" in cmd
                if not uploads and "-X DELETE" not in cmd:
                    wait_idle(live)
                code, out, err = sh.run(cmd)
                label = f"[{name}] {step.command.splitlines()[0][:90]}"
                if code != 0:
                    failures.append(f"{label}: exit {code}: {err[-500:]}")
                    continue
                if name == "walkthrough" and not ids and '"cloud_id"' in out:
                    body = json.loads(next(s for s in out.splitlines() if _is_json(s)))
                    ids["cloud"], ids["job"] = body["cloud_id"], body["job_id"]
                failures += [f"{label}: {p}" for p in check_output(step, out)]
    finally:
        sh.close()
    assert not failures, "README drifted:\n" + "\n".join(failures)
    # the files the walkthrough wrote are what it says they are
    sig = np.load(work / "hks.npy")
    pts = np.load(work / "pts.npy")
    assert sig.shape == (20000, 100) and pts.shape == (20000,)
    assert set(pts.dtype.names or ()) == {"xyz", "input_index"}
    assert (work / "part.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with np.load(work / "part.npz") as z:
        assert z["signature"].shape[1] == 100


def test_readme_parser_reads_steps_and_outputs() -> None:
    """The extraction itself: continuation lines, a loop, outputs vs descriptions."""
    steps = _steps(
        [
            "# a description",
            "curl -si x \\",
            "   -F y",
            "# HTTP/1.1 202 Accepted",
            '# {"a":1,',
            '#  "b":"job_..."}',
            "",
            "# next: described",
            "for i in 1 2; do",
            "  echo $i",
            "done",
            "C=1",
        ]
    )
    assert [s.command for s in steps] == [
        "curl -si x \\\n   -F y",
        "for i in 1 2; do\n  echo $i\ndone",
        "C=1",
    ]
    assert steps[0].shown == ["HTTP/1.1 202 Accepted", '{"a":1,', ' "b":"job_..."}']
    assert steps[1].shown == [] and steps[2].shown == []
    pattern = json_pattern('{"a":[...],"b":{"c":...},"d":[1, ...], "e":"x_...", ...}')
    assert pattern == {"a": [ANY], "b": {"c": ANY}, "d": [1], "e": "x_..."}
    assert matches(pattern, {"a": [3], "b": {"c": 0}, "d": [1, 2], "e": "x_12", "f": 0}) == []
    assert matches(pattern, {"a": [3], "b": {"c": 0}, "d": [2], "e": "y"}) != []
    good = Step("x", ["HTTP/1.1 202 Accepted", '{"cloud_id":"cld_01a26ec3...","status":"queued"}'])
    out = 'HTTP/1.1 202 Accepted\nx: y\n{"cloud_id":"cld_0123","status":"queued"}'
    assert check_output(good, out) == []
    assert check_output(good, out.replace("202 Accepted", "200 OK")) != []
    assert check_output(Step("x"), '{"type":"t","title":"x","status":422}') != []
