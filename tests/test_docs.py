"""Docs that run: every ``python -m lmc_kornia.*`` command line in the README, ``docs/``,
``data/README.md`` and the model card composes (Hydra rejects unknown keys and groups, and the
interpolations resolve); the cheap ones (``--help``, ``--cfg job``) run; the README's inference
snippet runs on a real pair."""

from __future__ import annotations

import ast
import re
import shlex
import subprocess
import sys

import pytest
import torch
from omegaconf import OmegaConf

from tests.helpers import CONF, ROOT, compose

DOCS = [
    ROOT / "README.md",
    ROOT / "data" / "README.md",
    ROOT / "src" / "lmc_kornia" / "weights" / "MODEL_CARD.md",
    *sorted((ROOT / "docs").glob("*.md")),
]
#: module -> (config folder, config name)
COMMANDS = {
    "train": (CONF, "train"),
    "evaluate": (CONF, "eval"),
    "prepare": (CONF, "prepare"),
    "hloc_filter": (CONF / "hloc", "hloc_filter"),
}
#: the shell variables the docs use
SHELL_VARS = {"D": "../shared/data", "IM": "['a.jpg','b.jpg']", "LMC_PREPARED": "outputs/prepared"}


def _code_blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.S)


def _commands_in(text: str, where: str, indented_only: bool) -> list[tuple[str, str]]:
    out = []
    for line in text.replace("\\\n", " ").splitlines():
        at = line.find("python -m lmc_kornia.")
        if at < 0 or "#" in line[:at] or (indented_only and line[:at].strip()):
            continue
        if not re.match(r"python -m lmc_kornia\.\w+(\s|$)", line[at:]):
            continue  # a title such as "python -m lmc_kornia.train: train LMCNet"
        out.append((where, re.split(r"\s(?:&&|\||;)\s", line[at:])[0]))
    return out


def doc_commands() -> list[tuple[str, str]]:
    """``(where, command line)`` of every ``python -m lmc_kornia.X`` in the docs' shell blocks, in
    the command-line modules' docstrings and in the configs' ``--help`` texts."""
    out = []
    for path in DOCS:
        for block in _code_blocks(path.read_text(), "bash"):
            out += _commands_in(block, path.relative_to(ROOT).as_posix(), False)
    for path in sorted((ROOT / "src" / "lmc_kornia").glob("*.py")):
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        out += _commands_in(doc, path.relative_to(ROOT).as_posix(), True)
    for path in sorted(CONF.rglob("*.yaml")):
        out += _commands_in(path.read_text(), f"conf/{path.relative_to(CONF).as_posix()}", True)
    return out


def _expand(cmd: str) -> str:
    cmd = re.sub(r"\$\{?(\w+)\}?", lambda m: SHELL_VARS.get(m.group(1), "X"), cmd)
    return re.sub(r"<[^<>]*>", "X", cmd)  # placeholders such as <run> or <posed scenes>


def _sweeps(overrides: list[str]) -> list[list[str]]:
    """A multirun's overrides as one list per combination (``a=x,y`` sweeps; lists are values)."""
    combos: list[list[str]] = [[]]
    for o in overrides:
        key, _, val = o.partition("=")
        vals = val.split(",") if "," in val and not val.startswith(("[", "{", "'", '"')) else [val]
        combos = [[*c, f"{key}={v}"] for c in combos for v in vals]
    return combos


COMMAND_LINES = doc_commands()


def test_the_docs_have_commands_of_every_cli():
    modules = {cmd.split()[2].removeprefix("lmc_kornia.") for _, cmd in COMMAND_LINES}
    assert modules == set(COMMANDS), modules


@pytest.mark.parametrize(("where", "cmd"), COMMAND_LINES, ids=[f"{w}:{c[:70]}" for w, c in COMMAND_LINES])
def test_every_documented_command_composes(where, cmd, tmp_path):
    args = shlex.split(_expand(cmd), comments=True)[2:]
    module = args.pop(0).removeprefix("lmc_kornia.")
    assert module in COMMANDS, f"{where}: unknown command {module}"
    config_dir, name = COMMANDS[module]
    if "--help" in args or "--cfg" in args:  # cheap: run it
        res = subprocess.run(
            [sys.executable, "-m", f"lmc_kornia.{module}", *args],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert res.returncode == 0, f"{where}: {cmd}\n{res.stderr[-2000:]}"
        return
    multirun = "-m" in args or "--multirun" in args
    overrides = [a for a in args if a not in ("-m", "--multirun")]
    bad = [a for a in overrides if a.startswith("-") or "=" not in a]
    assert not bad, f"{where}: not Hydra overrides: {bad} in {cmd}"
    for combo in _sweeps(overrides) if multirun else [overrides]:
        cfg = compose(name, combo, out_dir=tmp_path, config_dir=config_dir)
        # every interpolation of the command's own config resolves (the hydra node is Hydra's)
        OmegaConf.to_container(OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"]), resolve=True)


@pytest.mark.realdata
def test_readme_inference_snippet_runs_on_a_real_pair(data_dir):
    from lmc_kornia.twoview.io import read_pairs_file

    text = (ROOT / "README.md").read_text()
    tested = text.split("<!-- tested: tests/test_docs.py", 1)[1]
    (snippet,) = _code_blocks(tested, "python")[:1]
    pair = read_pairs_file(data_dir / "nerf_fox_a" / "pairs_with_gt.txt", data_dir / "nerf_fox_a")[0]
    code = snippet.replace('"img0.jpg"', repr(str(pair.image0))).replace('"img1.jpg"', repr(str(pair.image1)))
    assert code != snippet, "the README snippet no longer reads img0.jpg / img1.jpg"
    k = torch.from_numpy(pair.K0).float()[None]
    code = re.sub(r"^K0 = K1 = .*$", "K0 = K1 = _K", code, flags=re.M)
    ns: dict = {"_K": k}
    exec(compile(code, "README.md", "exec"), ns)
    n = len(ns["out"]["keypoints0"])
    assert n > 100 and ns["kp0"].shape == ns["kp1"].shape
    assert 0 < len(ns["kp0"]) < n  # it kept some and dropped some
    assert not ns["out"]["inlier_probs"].requires_grad


def test_no_placeholder_is_left_in_the_docs():
    # #28: the README's weights table showed a literal @@SIFT_THR@@
    left = {str(p.relative_to(ROOT)): re.findall(r"@@\w+@@", p.read_text()) for p in DOCS}
    assert not {k: v for k, v in left.items() if v}


def test_the_readmes_torch_bounds_are_pyprojects():
    import tomllib

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (torch_spec,) = [d for d in deps if d.startswith("torch")]
    assert f"`{torch_spec.replace(' ', '')}`" in (ROOT / "README.md").read_text()


def test_the_model_config_is_the_networks_default_conf(compose):
    """conf/model/lmcnet.yaml extends LMCNet.default_conf (a new switch is written once, in the
    network) and every key takes a ``model.<key>=`` override."""
    from lmc_kornia import LMCNet

    assert OmegaConf.to_container(compose("train", []).model) == LMCNet.default_conf
    assert "channels" not in OmegaConf.load(CONF / "model" / "lmcnet.yaml")
    cfg = compose("train", ["model.k_e=16", "model.side_info=[ratio]"])
    assert cfg.model.k_e == 16 and list(cfg.model.side_info) == ["ratio"]
    assert OmegaConf.to_container(compose("train", []).model) == LMCNet.default_conf  # not mutated
