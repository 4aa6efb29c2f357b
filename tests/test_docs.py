"""The documentation matches the code: the configuration table of docs/use.md, the README's drop-in example."""

import ast
import dataclasses
import re
import warnings
from pathlib import Path

import newton_vbd

ROOT = Path(__file__).resolve().parents[1]


def config_table() -> dict[str, str]:
    """Field → default, as docs/use.md's configuration table writes them (rows of several fields
    list as many defaults)."""
    page = (ROOT / "docs" / "use.md").read_text()
    table = page.split("| field | default | meaning |", 1)[1].split("\n\n", 1)[0]
    shown = {}
    for row in table.strip().splitlines()[1:]:
        fields, defaults = (cell.strip() for cell in row.strip("|").split(" | ")[:2])
        names = re.findall(r"`([a-z_]+)`", fields)
        values = [v.strip().strip("`") for v in re.split(r"`,\s*`|,\s+(?=`)", defaults)]
        assert len(names) == len(values), f"row {fields!r}: {len(names)} fields, {len(values)} defaults"
        shown.update(zip(names, values))
    return shown


def test_config_table_has_every_field_with_its_default():
    shown = config_table()
    fields = {f.name: f for f in dataclasses.fields(newton_vbd.VBDConfig)}
    assert sorted(shown) == sorted(fields), "docs/use.md's table and VBDConfig list different fields"
    defaults = newton_vbd.VBDConfig()
    for name, text in shown.items():
        if name == "rigid":
            assert text == "RigidConfig()" and defaults.rigid == newton_vbd.config.RigidConfig()
            continue
        assert ast.literal_eval(text) == getattr(defaults, name), f"{name}: the table says {text}"


def test_readme_drop_in_example_runs():
    """The README's drop-in example, as printed: a cloth pinned along one side swings down."""
    readme = (ROOT / "README.md").read_text()
    code = readme.split("## Drop-in", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    namespace = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # e.g. a coloring newton_vbd had to redo
        exec(compile(code, "README.md", "exec"), namespace)
    z = namespace["state_0"].particle_q.numpy()[:, 2]
    assert 0.0 < z.min() < 0.95 and z.max() <= 1.0 + 1e-6  # it fell from z = 1 m, above the ground
