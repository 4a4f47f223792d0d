"""Boot the qemu guest once and run one pytest selection in it.

The guest is ``qemu-system-x86_64 -accel tcg -cpu max`` (pure emulation: KVM hung at boot on
the machines this was written on, and TCG needs no /dev/kvm in CI) with the kernel and
initramfs from :mod:`.kernel`. The host's ``/`` is shared read-only over 9p and mounted in the
guest under a tmpfs overlay; a per-run folder under the cache is shared read-write and
bind-mounted in the guest at the same path, so the guest's pytest writes its JUnit XML, its
report stream and its output where the host reads them. The guest runs the host's own
interpreter (``sys.executable``) in the host's working directory.

No qemu outlives a run: qemu runs in its own process group with ``-no-reboot`` (the guest's
``reboot -f`` ends it); on the host's timeout, an exception or Ctrl-C the group is killed; the
kernel kills qemu if the host process dies (``setpriv --pdeathsig KILL``); and the guest's init runs
pytest under its own ``timeout`` and powers off when it expires.
"""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from .errors import VcanGuestError
from .kernel import PreparedKernel, prepare

#: Set in the guest's environment: the plugin then uses the guest's native vcan and never
#: boots another guest.
IN_GUEST_ENV = "AMDRIVE_VCAN_IN_GUEST"
#: Path of the JSON-lines report stream the guest's plugin writes (one report per line).
REPORT_ENV = "AMDRIVE_VCAN_REPORT"

QEMU = "qemu-system-x86_64"
QEMU_CPU = "max"
#: the whole guest run: the vcan selection took 346 s in the TCG guest on a loaded machine
#: (the two-process scenario alone ~4.5 min), so 600 s left too little margin
DEFAULT_TIMEOUT_S = 1200.0
DEFAULT_MEMORY_MIB = 1024
#: vCPUs (``-smp``). Two (multi-threaded TCG, a host thread each) did not make the real-time
#: two-process scenario possible (run 2026-12-21: the simulated world ran at ~6 % of real
#: time, see tests/sim/test_two_processes_vcan.py) and the vcan selection is proven with one.
DEFAULT_CPUS = 1

# Host variables the guest's pytest sees; the rest of the host environment stays out.
_PASSED_ENV = (
    "PATH VIRTUAL_ENV PYTHONPATH PYTHONHASHSEED LANG LC_ALL TZ PYTEST_ADDOPTS HYPOTHESIS_PROFILE CI"
).split()


@dataclass(frozen=True)
class GuestResult:
    """What one guest run produced.

    Attributes
    ----------
    exit_code
        The guest pytest's exit status.
    output
        The guest pytest's stdout and stderr.
    junit_xml
        The guest's JUnit XML report (in the run folder, kept after the run).
    report_stream
        JSON lines of pytest reports (:data:`REPORT_ENV`), read by the plugin.
    boot_s
        Wall time from starting qemu until the guest's vcan0/vcan1 were up.
    total_s
        Wall time of the whole run, boot and power-off included.
    run_dir
        The run folder (console.log, pytest.out, junit.xml, reports.jsonl).
    """

    exit_code: int
    output: str
    junit_xml: Path
    report_stream: Path
    boot_s: float
    total_s: float
    run_dir: Path


def qemu_missing_reason() -> str | None:
    """Why no guest can be booted here (None when qemu is installed)."""
    if shutil.which(QEMU) is None:
        return f"{QEMU} not found (apt-get install qemu-system-x86)"
    return None


def run_pytest(
    pytest_args: Sequence[str],
    *,
    kernel: PreparedKernel | None = None,
    cwd: Path | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    memory_mib: int = DEFAULT_MEMORY_MIB,
    cpus: int = DEFAULT_CPUS,
    runs_dir: Path | None = None,
    keep_runs: int = 5,
) -> GuestResult:
    """Boot the guest, run ``python -m pytest <pytest_args>`` in it, and power it off.

    Parameters
    ----------
    pytest_args
        Arguments for the guest's pytest (node ids, ``-m vcan``, ...).
    kernel
        The prepared kernel; default: :func:`.kernel.prepare` (cached, or fetched now).
    cwd
        Working directory of the guest's pytest; default the current one.
    timeout_s
        Wall-clock limit for the whole run; on expiry qemu is killed and an error raised.
    memory_mib
        Guest RAM; the overlay's writes live in it.
    cpus
        Guest vCPUs (``-smp``).
    runs_dir
        Where the run folder goes; default ``<cache>/runs``.
    keep_runs
        Run folders to keep in the cache (the oldest are removed).

    Raises
    ------
    VcanGuestError
        qemu is missing, ``cpus`` < 1, the guest failed to boot, or the run timed out.
    """
    missing = qemu_missing_reason()
    if missing is not None:
        raise VcanGuestError(missing)
    if cpus < 1:
        raise VcanGuestError(f"cpus: must be >= 1, got {cpus}")
    kernel = kernel or prepare()
    cwd = (cwd or Path.cwd()).resolve()
    runs = runs_dir or kernel.folder.parent / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    _prune(runs, keep_runs)
    run_dir = Path(tempfile.mkdtemp(dir=runs, prefix=time.strftime("%Y%m%dT%H%M%S-")))
    junit = run_dir / "junit.xml"
    stream = run_dir / "reports.jsonl"
    # The guest's own limit ends pytest a little before the host gives up on qemu.
    guest_timeout_s = max(1, int(timeout_s) - 5)
    _write_run_files(
        run_dir, pytest_args, cwd=cwd, junit=junit, stream=stream, timeout_s=guest_timeout_s
    )

    accel = "tcg,thread=multi" if cpus > 1 else "tcg"
    cmd = [
        QEMU, "-accel", accel, "-cpu", QEMU_CPU, "-smp", str(cpus), "-m", str(memory_mib),
        "-nodefaults", "-no-user-config", "-display", "none", "-no-reboot",
        "-kernel", str(kernel.vmlinuz), "-initrd", str(kernel.initramfs),
        "-append", "console=ttyS0 panic=-1 quiet loglevel=3 rdinit=/init",
        "-serial", f"file:{run_dir / 'console.log'}",
        "-virtfs", "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,"
        "multidevs=remap",
        "-virtfs", f"local,path={run_dir},mount_tag=results,security_model=none,multidevs=remap",
    ]  # fmt: skip
    if shutil.which("setpriv"):  # util-linux: the kernel SIGKILLs qemu if this process dies
        cmd = ["setpriv", "--pdeathsig", "KILL", "--", *cmd]
    start = time.monotonic()
    start_wall = time.time()
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        qemu_out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired as e:
        raise VcanGuestError(
            f"vcan guest timed out after {timeout_s:.0f} s; console:\n{_tail(run_dir)}"
        ) from e
    finally:
        _kill_group(proc)
    total_s = time.monotonic() - start

    error = run_dir / "guest-error"
    exit_file = run_dir / "exit_code"
    if error.is_file() or not exit_file.is_file():
        why = error.read_text().strip() if error.is_file() else "no exit status written"
        raise VcanGuestError(
            f"vcan guest failed ({why}); qemu exited {proc.returncode}: "
            f"{qemu_out.decode(errors='replace').strip()}\nconsole:\n{_tail(run_dir)}"
        )
    ready = run_dir / "ready"
    boot_s = ready.stat().st_mtime - start_wall if ready.is_file() else float("nan")
    output_file = run_dir / "pytest.out"
    return GuestResult(
        exit_code=int(exit_file.read_text().strip()),
        output=output_file.read_text(errors="replace") if output_file.is_file() else "",
        junit_xml=junit,
        report_stream=stream,
        boot_s=boot_s,
        total_s=total_s,
        run_dir=run_dir,
    )


def _write_run_files(
    run_dir: Path,
    pytest_args: Sequence[str],
    *,
    cwd: Path,
    junit: Path,
    stream: Path,
    timeout_s: int,
) -> None:
    env = {name: os.environ[name] for name in _PASSED_ENV if name in os.environ}
    env |= {name: value for name, value in os.environ.items() if name.startswith("AMDRIVE_")}
    env |= {IN_GUEST_ENV: "1", REPORT_ENV: str(stream), "HOME": "/tmp", "TMPDIR": "/tmp"}
    env.pop("AMDRIVE_VCAN_CACHE", None)
    exports = "".join(f"export {name}={shlex.quote(value)}\n" for name, value in env.items())
    argv = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", f"--junitxml={junit}",
            *pytest_args]  # fmt: skip
    (run_dir / "run.sh").write_text(
        f"{exports}cd {shlex.quote(str(cwd))} || exit 4\nexec {shlex.join(argv)}\n"
    )
    (run_dir / "guest.env").write_text(
        f"RESULTS_DIR={shlex.quote(str(run_dir))}\nTIMEOUT_S={timeout_s}\n"
    )


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


def _tail(run_dir: Path, lines: int = 30) -> str:
    console = run_dir / "console.log"
    if not console.is_file():
        return "(no console output)"
    return "\n".join(console.read_text(errors="replace").splitlines()[-lines:])


def _prune(runs: Path, keep: int) -> None:
    # Only folders older than any run may still be live: another pytest may be using the rest.
    stale_before = time.time() - 2 * DEFAULT_TIMEOUT_S
    old = sorted(p for p in runs.iterdir() if p.is_dir())
    for path in old[: max(0, len(old) - keep + 1)]:
        if path.stat().st_mtime < stale_before:
            shutil.rmtree(path, ignore_errors=True)
