"""The installed package (not the editable checkout) is complete: a wheel built from the
repository carries every subpackage, the configs and the prompts, and a language-model
design runs from it, outside the checkout, against the loopback server."""

import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from llm_server import FakeOpenAI

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_for_the_wheel():
    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for p in (ROOT / "gencontrol_jax").rglob("__init__.py")
    }
    assert found <= listed, f"add {sorted(found - listed)} to [tool.setuptools] packages"
    assert "gencontrol_jax.prompts" in listed


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The wheel, built without network (the dev extras bring setuptools) and installed
    into a bare folder."""
    tmp = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(ROOT),
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp / "dist"),
            "-q",
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = (tmp / "dist").glob("gencontrol_jax-*.whl")
    target = tmp / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "--target",
            str(target),
            str(wheel),
            "-q",
        ],
        check=True,
        capture_output=True,
    )
    return wheel, target


def test_wheel_carries_prompts_and_configs(installed):
    wheel, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in ("system.md", "propose.md", "modify.md", "repair.md", "guidance/chattering.md"):
        assert f"gencontrol_jax/prompts/{f}" in names, f
    assert "gencontrol_jax/configs/paper_case.toml" in names
    assert "gencontrol_jax/configs/linear/unstable_first_order.toml" in names


def test_llm_design_runs_from_the_installed_package(installed, tmp_path):
    _, target = installed
    server = FakeOpenAI()
    server.queue += ["good"]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "GENCONTROL_PROMPTS")}
    env.update(PYTHONPATH=str(target), OPENAI_API_KEY="test")
    try:
        where = subprocess.run(
            [
                sys.executable,
                "-c",
                "import gencontrol_jax.search.llm as m; print(m.__file__, m.PROMPTS)",
            ],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        assert all(Path(p).is_relative_to(target) for p in where), where
        res = subprocess.run(
            [
                sys.executable,
                "-m",
                "gencontrol_jax.cli",
                "design",
                "--llm",
                "openai/fake-model",
                "--api-base",
                server.url,
                "--max-attempts",
                "2",
                "--population",
                "8",
                "--generations",
                "2",
                "--no-batch",
                "--no-report",
                "--out",
                str(tmp_path / "run"),
            ],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=900,
        )
        assert res.returncode == 0, res.stderr[-2000:]
        assert len(server.requests) == 1  # the model was asked, from the installed prompts
        system = server.requests[0]["body"]["messages"][0]["content"]
        from gencontrol_jax.search.capabilities import rules_text

        assert rules_text() in system  # the installed system.md, filled with the checker's rules
        assert "AdaptiveSMC" in res.stdout
    finally:
        server.close()
