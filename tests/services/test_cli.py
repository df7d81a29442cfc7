"""The installed `structrl` console script: its subcommands, their help, and how it reports bad input."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import tyro

from services.awac_run import AWACOptions

STRUCTRL = Path(sys.executable).parent / "structrl"  # the console script of this environment
SUBCOMMANDS = ("demos", "sft", "eval", "dilution", "train", "sweep", "plot", "quickstart", "import-checkpoint",
               "serve", "client-demo", "robot-sim", "awac", "stack")  # fmt: skip


def _structrl(*args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(STRUCTRL), *args], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "COLUMNS": "200", **env})  # fmt: skip


def test_help_lists_every_subcommand():
    r = _structrl("--help")
    assert r.returncode == 0, r.stderr
    usage = r.stdout.splitlines()[0]
    assert usage == f"usage: structrl [-h] {{{','.join(SUBCOMMANDS)}}}", usage
    for name in SUBCOMMANDS:
        assert f"• {name} " in r.stdout, name


def test_an_unknown_subcommand_is_an_error():
    r = _structrl("evl", "--checkpoint", "x")
    assert r.returncode == 2
    assert "evl" in r.stderr and r.stdout == ""


def test_a_validation_error_is_one_line_and_exit_status_2(tmp_path):
    missing = tmp_path / "nonexistent"
    r = _structrl("eval", "--checkpoint", str(missing))
    assert r.returncode == 2
    assert r.stderr.splitlines() == [f"structrl eval: error: checkpoint not found: {missing}"], r.stderr
    # a config's own check (__post_init__) is reported the same way, with the whole subcommand path
    r = _structrl("stack", "up", "--checkpoint", str(missing), "--no-prometheus")
    assert r.returncode == 2
    assert r.stderr.splitlines() == [f"structrl stack up: error: stack up needs --checkpoint pointing at a "
                                     f"checkpoint, got {missing}"], r.stderr  # fmt: skip
    # STRUCTRL_DEBUG shows where it came from
    r = _structrl("eval", "--checkpoint", str(missing), STRUCTRL_DEBUG="1")
    assert r.returncode == 1 and "Traceback" in r.stderr


def test_stack_subcommands_take_only_their_own_flags():
    r = _structrl("stack", "status", "--help")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: structrl stack status [-h] [--dir STR]"), r.stdout
    assert "--checkpoint" not in r.stdout
    r = _structrl("stack", "--help")
    assert r.returncode == 0 and "{up,down,status,restart}" in r.stdout
    r = _structrl("stack", "down", "--checkpoint", "x")
    assert r.returncode == 2
    r = _structrl("stack", "restart", "--service", "nginx")
    assert r.returncode == 2 and "nginx" in r.stderr


def test_awac_options_pass_through_the_learner_command_line():
    """`structrl stack up` starts the learner with `AWACOptions.to_argv()`; the awac parser reads the
    same options back, and only the ones set away from their defaults are on the command line."""
    opts = AWACOptions(sigma=0.2, actor_lr=1e-4, keep_versions=None, batch_size=16, method="gaussian", prefetch=True)
    argv = opts.to_argv()
    assert argv == ["--method", "gaussian", "--sigma", "0.2", "--batch-size", "16", "--keep-versions", "None",
                    "--actor-lr", "0.0001", "--prefetch"]  # fmt: skip
    assert tyro.cli(AWACOptions, args=argv) == opts
    assert AWACOptions().to_argv() == []
    bf16 = AWACOptions(critic_precision="bfloat16")
    assert bf16.to_argv() == ["--critic-precision", "bfloat16"]
    assert tyro.cli(AWACOptions, args=bf16.to_argv()) == bf16


def test_an_unknown_critic_precision_is_a_usage_error_naming_the_flag():
    r = _structrl("awac", "--checkpoint", "x", "--critic-precision", "float16")
    assert r.returncode == 2 and "--critic-precision" in r.stderr


def test_demos_that_record_images_get_a_folder_of_their_own():
    from services.cli import DemosConfig, default_demo_dir

    assert default_demo_dir("PushCube-v1", "pd_ee_delta_pose", 10, 0).name == "pd_ee_delta_pose-n10-seed0"
    rgb = default_demo_dir("PushCube-v1", "pd_ee_delta_pose", 10, 0, cameras=("base", "hand"), image_size=64)
    assert rgb.name == "pd_ee_delta_pose-rgb64-base+hand-n10-seed0"
    assert tyro.cli(DemosConfig, args=["--cameras", "base", "hand", "--image-size", "96"]).cameras == ("base", "hand")
