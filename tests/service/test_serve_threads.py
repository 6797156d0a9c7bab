"""The API process runs BLAS single-threaded unless its environment says otherwise
(``service.serve.single_blas_thread``)."""

from __future__ import annotations

import os
import subprocess
import sys

from service.serve import BLAS_THREAD_VARS

PROBE = (
    "from service.serve import single_blas_thread; single_blas_thread(); "
    "import numpy; from threadpoolctl import threadpool_info; "
    "print(sorted({i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'}))"
)


def _blas_threads(env: dict[str, str]) -> str:
    out = subprocess.run(
        [sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


def test_api_process_has_one_blas_thread() -> None:
    env = {k: v for k, v in os.environ.items() if k not in BLAS_THREAD_VARS}
    assert _blas_threads(env) == "[1]"


def test_an_operator_setting_wins() -> None:
    env = {k: v for k, v in os.environ.items() if k not in BLAS_THREAD_VARS}
    env["OPENBLAS_NUM_THREADS"] = "3"
    probe = (
        "import os; from service.serve import single_blas_thread; single_blas_thread(); "
        "print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['MKL_NUM_THREADS'])"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["3", "1"]
