"""Option errors: every flag a message names exists, a typo gets the command's
own usage and the closest option, a misspelt choice the closest choice."""

from __future__ import annotations

import argparse
import ast
import os
import re

import pytest

from mrviz.cli import build_parser, main

SRC = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src", "mrviz")


def _all_options() -> dict[str, set[str]]:
    """Every ``--option`` of every command (``mrviz``'s own under "")."""
    parser = build_parser()
    out = {"": {o for a in parser._actions for o in a.option_strings}}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out[name] = {o for a in sub._actions for o in a.option_strings}
                for a in sub._actions:  # spark-cluster's own sub-commands
                    if isinstance(a, argparse._SubParsersAction):
                        for sname, ssub in a.choices.items():
                            out[f"{name} {sname}"] = {o for b in ssub._actions
                                                      for o in b.option_strings}
    return out


def _message_flags() -> dict[str, list[str]]:
    """``--flag`` words in the string literals of the source (not in help
    texts: those are the options' own), by file."""
    found: dict[str, list[str]] = {}
    for root, _dirs, files in os.walk(SRC):
        for name in files:
            if not name.endswith(".py"):
                continue
            path = os.path.join(root, name)
            tree = ast.parse(open(path).read())
            helps = set()
            for node in ast.walk(tree):
                body = getattr(node, "body", None)
                if isinstance(body, list) and body and isinstance(body[0], ast.Expr) \
                        and isinstance(body[0].value, ast.Constant):
                    helps.add(id(body[0].value))  # a docstring
                if isinstance(node, ast.Call):
                    for kw in node.keywords:
                        if kw.arg in ("help", "description", "metavar"):
                            helps.update(id(n) for n in ast.walk(kw.value))
                    if getattr(node.func, "attr", "") in ("add_argument",):
                        helps.update(id(n) for a in node.args for n in ast.walk(a))
            for node in ast.walk(tree):
                if isinstance(node, ast.Constant) and isinstance(node.value, str) \
                        and id(node) not in helps:
                    for flag in re.findall(r"(?<![\w-])--[a-z][a-z-]*[a-z]", node.value):
                        found.setdefault(os.path.relpath(path, SRC), []).append(flag)
    return found


#: Flags of other programs that mrviz starts (Spark's master and workers).
FOREIGN = {"engines/spark_cluster.py": {"--host", "--work-dir"}}


def test_every_flag_an_error_message_names_exists():
    options = set().union(*_all_options().values())
    missing = {f"{path}: {flag}" for path, flags in _message_flags().items() for flag in flags
               if flag not in options and flag not in FOREIGN.get(path, ())}
    assert not missing, sorted(missing)
    # and the scan finds them (the test would pass on an empty scan)
    assert "--point-scalar" in _message_flags()["jobs/volume_render.py"]


def test_convert_names_its_own_scalar_option(tmp_path, capsys):
    import meshio
    import numpy as np

    p = tmp_path / "m.vtu"
    meshio.write(str(p), meshio.Mesh(np.eye(4, 3), [("tetra", np.array([[0, 1, 2, 3]]))],
                                     point_data={"a": np.zeros(4), "b": np.ones(4)}))
    assert main(["convert", str(p), "-o", str(tmp_path / "m.tets")]) == 2
    err = capsys.readouterr().err
    assert "--point-scalar" in err and "--scalar " not in err
    assert "--point-scalar" in _all_options()["convert"]
    assert main(["volume-render", str(p), "-o", str(tmp_path / "x.png"), "--engine",
                 "inline"]) == 2
    assert "choose a point scalar with --scalar" in capsys.readouterr().err


@pytest.mark.parametrize("argv, usage, hint", [
    (["render", "m.ply", "-o", "x.png", "--azimth", "30"], "usage: mrviz render",
     "unknown option --azimth (did you mean --azimuth?)"),
    (["isosurface", "v.nii", "--level", "3", "-o", "o", "--spacng", "1", "1", "1"],
     "usage: mrviz isosurface", "--spacng (did you mean --spacing?)"),
    (["volume-render", "v.nii", "-o", "x.png", "--tf", "bone", "--setp", "1"],
     "usage: mrviz volume-render", "--setp (did you mean --step?)"),
    # a misspelt value: one line, with the closest choice
    (["render", "m.ply", "-o", "x.png", "--effect", "glas"], "mrviz render: error:",
     "did you mean 'glass'?"),
    (["rendr", "m.ply"], "mrviz: error:", "did you mean 'render'?"),
])
def test_a_typo_gets_the_commands_usage_and_the_closest_option(capsys, argv, usage, hint):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(usage) and hint in err, err
    assert err.strip().splitlines()[-1].startswith("mrviz")
