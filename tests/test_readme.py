import re
from pathlib import Path

from worker.params import SkinParams

README = Path(__file__).resolve().parents[1] / "README.md"


def test_parameter_table_matches_skinparams():
    table = README.read_text().split("## Parameters", 1)[1].split("\n## ", 1)[0]
    rows = {m.group(1): m.group(2).strip() for m in re.finditer(r"^\| `(\w+)` \| ([^|]+)\|", table, re.M)}
    assert set(rows) == set(SkinParams.model_fields)
    defaults = SkinParams()
    for name, shown in rows.items():
        value = getattr(defaults, name)
        if value in (None, [], {}):
            continue
        if isinstance(value, bool):
            assert shown == f"`{str(value).lower()}`", name
        elif isinstance(value, str):
            assert shown == f"`{value}`", name
        else:
            assert float(shown) == float(value), name
