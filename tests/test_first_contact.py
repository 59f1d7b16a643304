"""First contact (issue 32, items 1, 2, 3, 7, 8): what a new user meets first does what
the README and the help promise."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _help(main, argv, capsys) -> str:
    with pytest.raises(SystemExit):
        main([*argv, "--help"])
    return capsys.readouterr().out


def test_export_offers_every_format_of_the_python_api(capsys):
    """Item 2: `mcnn export --format` lists exactly mcnn.export.FORMATS (block included)."""
    from mcnn.cli import main
    from mcnn.export import FORMATS

    text = _help(main, ["export"], capsys)
    (choices,) = set(re.findall(r"--format \{([a-z0-9,-]+)\}", text))  # usage and options agree
    assert tuple(choices.split(",")) == FORMATS and "block" in FORMATS


def test_scene_help_names_every_built_in_scene(capsys):
    """Item 3: the --scene help is generated from the registry, so it cannot go stale."""
    from rendering.cli import main
    from rendering.scene.builtin import BUILTIN

    text = " ".join(_help(main, ["render"], capsys).split())
    assert len(BUILTIN) >= 6 and all(name in text for name in BUILTIN)


def test_a_render_without_out_writes_out_scene_exr(tmp_path, monkeypatch, capsys):
    """Item 7: the default --out is out/SCENE.exr (as pbrt-v4 and Mitsuba 3 write a file)."""
    from rendering.cli import main

    monkeypatch.chdir(tmp_path)
    argv = ["render", "--scene", "door", "--spp", "1", "--width", "8", "--height", "8", "--no-progress"]
    assert main(argv) == 0
    assert (tmp_path / "out" / "door.exr").is_file() and (tmp_path / "out" / "door.png").is_file()
    assert main(argv) == 2  # and it is never replaced silently
    assert "--overwrite" in capsys.readouterr().err


def test_readme_set_up_works_on_a_pep_668_python():
    """Item 8: the set-up shows the venv step and how to get the CPU-only torch, and installs
    torch==2.13.0 before the project (a plain `torch` pulls a CUDA build)."""
    readme = (ROOT / "README.md").read_text()
    start = readme.index("## Set-up")
    setup = readme[start : readme.index("\n## ", start + 1)]
    assert "python3 -m venv .venv && . .venv/bin/activate" in setup
    assert "--index-url" in setup and "download.pytorch.org/whl/cpu" in setup
    assert setup.index("torch==2.13.0") < setup.index("pip install -e")


@pytest.mark.slow
def test_nothing_a_guided_render_calls_compiles_after_its_clock_starts(tmp_path):
    """Item 1: everything a guided render calls is compiled (or loaded from numba's cache)
    by the steps `render` takes before its clock starts (the path loop's warm-up, the
    unguided loop's for the fallback's probe, and the guide's own), so a time budget never
    pays for it. In a fresh process: those steps,
    then a count of every numba dispatcher's compiled signatures, then a render; the
    render must add none."""
    script = tmp_path / "warm.py"
    script.write_text(
        "import sys\n"
        "from numba.core.registry import CPUDispatcher\n"
        "from rendering.driver import RenderSettings, render\n"
        "from rendering.guiding import make_guide\n"
        "from rendering.scene.builtin import builtin_scene\n"
        "from rendering.scene.packed import pack\n"
        "from rendering.tracer import pathtracer_numba as pn\n"
        "method = sys.argv[1]\n"
        "scene = builtin_scene('door')\n"
        "settings = RenderSettings(width=16, height=16, spp=4, seed=0)\n"
        "guide = make_guide(method, scene)\n"
        "pn.warm_up(pack(scene).compiled, settings, guide.tables())\n"
        "pn.warm_up(pack(scene).compiled, settings, None)  # the time budget's unguided probe\n"
        "guide.warm_up()\n"
        "def compiled():\n"
        "    found = {}\n"
        "    for name, module in list(sys.modules.items()):\n"
        "        if name.startswith('rendering'):\n"
        "            for key, value in vars(module).items():\n"
        "                if isinstance(value, CPUDispatcher):\n"
        "                    found[name + '.' + key] = len(value.signatures)\n"
        "    for kind, loop in pn._PATH_LOOPS.items():\n"
        "        found[f'path_loop {kind}'] = len(loop.signatures)\n"
        "    return found\n"
        "before = compiled()\n"
        "render(scene, settings, guide=guide, time_budget=2.0)\n"
        "after = compiled()\n"
        "new = {k: v for k, v in after.items() if v > before.get(k, 0)}\n"
        "assert not new, f'compiled inside the render: {new}'\n"
        "print(len(before), 'dispatchers, none compiled inside the render')\n"
    )
    for method in ("sd-tree", "q-learning", "neural"):
        done = subprocess.run(
            [sys.executable, str(script), method], capture_output=True, text=True, timeout=600, cwd=tmp_path
        )
        assert done.returncode == 0, done.stdout[-1000:] + done.stderr[-2000:]
        assert "none compiled inside the render" in done.stdout
