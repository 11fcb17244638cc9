"""Bad input on the command line: exit status 2, one line naming the file, table and key (or
the output path), never a traceback.

One fixture runs the representative cases, each stopping before anything is compiled: a
train and a sweep case as CLI subprocesses, started at once (a fresh process's stderr and exit
status), the others through :func:`rmjax.cli.main` in this process (a CLI process costs about
3 s of imports). A read-only directory is a read-only tmpfs mount
when running as root (root writes through file modes), else a directory of mode 0555; a full
disk is a 64 KiB tmpfs filled up before the run (both mounts need root: skipped without).
"""

from __future__ import annotations

import contextlib
import errno
import io
import os
import subprocess
import sys

import pytest

from rmjax.cli import main
from rmjax.cli.outdir import output_errors, prepare_output_dir
from rmjax.errors import UserError, output_error

from conftest import ROOT, run_main

EXPERIMENT = 'name = "t"\n[defaults]\nsteps = 10\n[[grid]]\nenv = "office-t3"\n'


def _mount_tmpfs(path, options: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    try:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                              capture_output=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return False
    return done.returncode == 0


def _read_only_dir(path) -> bool:
    if os.geteuid() != 0:
        path.mkdir()
        path.chmod(0o555)
        return True
    return _mount_tmpfs(path, "ro,size=64k")


def _full_disk(path) -> bool:
    if not _mount_tmpfs(path, "size=64k"):
        return False
    with contextlib.suppress(OSError), open(path / "filler", "wb") as f:
        while True:
            f.write(b"\0" * 4096)
            f.flush()
    return True


def _main_in(cwd, args) -> tuple[int, str, str]:
    """``(status, stdout, stderr)`` of the CLI run in this process, in directory ``cwd``."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.chdir(cwd), contextlib.redirect_stdout(out), \
            contextlib.redirect_stderr(err), pytest.raises(SystemExit) as info:
        main(list(args))
    return info.value.code, out.getvalue(), err.getvalue()


# The cases run as subprocesses; the rest run in this process.
SUBPROCESS_CASES = ("set_abc", "toml_list")


@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory):
    """``case -> (status, stdout, stderr)``, or ``None`` where the case cannot be set up."""
    tmp = tmp_path_factory.mktemp("badinput")
    (tmp / "afile").write_text("not a directory\n")
    (tmp / "ok.toml").write_text(EXPERIMENT)
    (tmp / "bad.toml").write_text(EXPERIMENT + 'qlearning.lr = "fast"\n')
    mounts = []
    train = ["train", "office-t3", "--steps", "10", "--no-progress"]
    cases = {
        "set_abc": train + ["--out", "o", "--set", "qlearning.lr=abc"],
        "toml_list": ["sweep", "bad.toml", "--list"],
        "under_file": train + ["--out", "afile/sub"],
    }
    if _read_only_dir(tmp / "ro"):
        mounts += [tmp / "ro"] if os.geteuid() == 0 else []
        cases["ro_train"] = train + ["--out", "ro"]
        cases["ro_sweep"] = ["sweep", "ok.toml", "--results", "ro", "--no-progress"]
    if _full_disk(tmp / "full"):
        mounts.append(tmp / "full")
        cases["full_train"] = train + ["--out", "full/run"]
        cases["full_sweep"] = ["sweep", "ok.toml", "--results", "full", "--no-progress"]
    env = dict(os.environ, RMJAX_CPU_DEVICES="1",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    procs = {name: subprocess.Popen([sys.executable, "-m", "rmjax", *args], cwd=tmp, env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name, args in cases.items() if name in SUBPROCESS_CASES}
    try:
        results = {name: _main_in(tmp, args) for name, args in cases.items()
                   if name not in SUBPROCESS_CASES}
        for name, proc in procs.items():
            out, err = proc.communicate(timeout=300)
            results[name] = (proc.returncode, out, err)
        yield {"tmp": tmp, **results}
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
        for m in mounts:
            subprocess.run(["umount", "-l", str(m)], capture_output=True)
        if (tmp / "ro").exists() and os.geteuid() != 0:
            (tmp / "ro").chmod(0o755)


def _one_line_error(result, *wants: str) -> str:
    if result is None:
        pytest.skip("needs a tmpfs mount (root)")
    status, out, err = result
    assert "Traceback" not in err and "Traceback" not in out, err
    assert status == 2, (status, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rmjax: error: "), err
    for want in wants:
        assert want in lines[0], (want, lines[0])
    return lines[0]


def test_learner_values_fail_at_resolution_naming_the_key(cli_runs):
    _one_line_error(cli_runs["set_abc"], "--set: key 'qlearning.lr': expected a number > 0, "
                                         "got 'abc'")
    _one_line_error(cli_runs["toml_list"], "bad.toml: [[grid]] #1: key 'qlearning.lr': "
                                           "expected a number > 0, got 'fast'")


def test_output_path_under_a_file(cli_runs):
    _one_line_error(cli_runs["under_file"], "--out afile/sub: cannot write the output there:",
                    "is a file, not a directory")


@pytest.mark.parametrize("case, option", [("ro_train", "--out ro"), ("ro_sweep", "--results ro")])
def test_read_only_output_directory(cli_runs, case, option):
    reason = "permission denied" if os.geteuid() != 0 else "read-only file system"
    _one_line_error(cli_runs.get(case), f"{option}: cannot write the output there: {reason}")


@pytest.mark.parametrize("case, option", [("full_train", "--out full/run"),
                                          ("full_sweep", "--results full")])
def test_full_disk(cli_runs, case, option):
    _one_line_error(cli_runs.get(case), f"{option}: cannot write the output there: no space "
                                        "left on the device")


@pytest.mark.parametrize("setting, want", [
    ("qlearning.lr=-1", "--set: key 'qlearning.lr': expected a number > 0, got -1"),
    ("qlearning.epsilon=1.5", "--set: key 'qlearning.epsilon': expected a number in [0, 1], "
                              "got 1.5"),
    ("qlearning.gamma=0", "key 'qlearning.gamma': expected a number in (0, 1], got 0"),
    ("qlearning.lrr=0.1", "unknown key 'qlearning.lrr' (did you mean 'qlearning.lr'?)"),
    ("step=10", "--set: unknown key 'step' (did you mean 'steps'?)"),
    ("qlerning.lr=0.1", "unknown key 'qlerning' (did you mean 'qlearning'?)"),
    ("env_options.episode_lenght=9", "unknown option 'episode_lenght' (did you mean "
                                     "'episode_length'?)"),
])
def test_bad_settings_in_process(capsys, tmp_path, setting, want):
    code, _, err = run_main(capsys, "train", "office-t3", "--steps", "10", "--out",
                            str(tmp_path / "o"), "--set", setting)
    assert code == 2 and err.count("\n") == 1 and want in err, err
    assert not (tmp_path / "o").exists()  # nothing was written


def test_enospc_from_a_real_write_is_one_line(tmp_path):
    """Writing to /dev/full fails with ENOSPC (and no file name), as a full disk does."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    with pytest.raises(UserError, match=r"^--out .*: cannot write the output there: no space "
                                        r"left on the device$"):
        with output_errors(tmp_path, "--out"), open("/dev/full", "wb", buffering=0) as f:
            f.write(b"x")
    with pytest.raises(FileNotFoundError):  # another path's error is not the output's
        with output_errors(tmp_path, "--out"):
            open(tmp_path.parent / "no-such-dir" / "f", "rb")
    assert prepare_output_dir(tmp_path / "a" / "b", "--out").is_dir()
    assert not list((tmp_path / "a" / "b").iterdir())  # the probe file is gone


def test_output_error_reasons(tmp_path):
    out = tmp_path / "out"
    denied = output_error(PermissionError(errno.EACCES, "Permission denied",
                                          str(out / "config.json")), out, "--out")
    assert str(denied) == (f"--out {out}: cannot write the output there: permission denied "
                           f"(writing {out / 'config.json'})")
    assert output_error(PermissionError(errno.EACCES, "Permission denied", "/etc/x"), out,
                        "--out") is None


@pytest.mark.slow
def test_disk_filling_up_during_a_run(tmp_path):
    """Disks with room for the first files only: the run, and the sweep (which does not go
    on to its next run), stop with the one-line error."""
    small = {name: tmp_path / name for name in ("train", "sweep")}
    if not all(_mount_tmpfs(path, "size=16k") for path in small.values()):
        for path in small.values():
            subprocess.run(["umount", "-l", str(path)], capture_output=True)
        pytest.skip("needs a tmpfs mount (root)")
    (tmp_path / "two.toml").write_text(
        'name = "two"\n[defaults]\nsteps = 300\n[[grid]]\nenv = "office-t3"\n'
        'algo = ["cpb", "crm"]\n')
    common = ["--no-progress", "--processes", "inline"]
    env = dict(os.environ, RMJAX_CPU_DEVICES="1",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    args = {"train": ["train", "office-t3", "--steps", "300", *common, "--out",
                      str(small["train"] / "run")],
            "sweep": ["sweep", str(tmp_path / "two.toml"), "--results", str(small["sweep"]),
                      "--no-report", *common]}
    try:
        procs = {k: subprocess.Popen([sys.executable, "-m", "rmjax", *a], env=env, text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE)
                 for k, a in args.items()}
        done = {k: (p.communicate(timeout=600), p.returncode) for k, p in procs.items()}
        went_on = (small["sweep"] / "two" / "office-t3__crm").exists()
    finally:
        for path in small.values():
            subprocess.run(["umount", "-l", str(path)], capture_output=True)
    for name, ((out, err), status) in done.items():
        _one_line_error((status, out, err), "no space left on the device")
    assert not went_on
