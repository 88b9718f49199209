"""Issue 15 item 6: every bad input in docs/bad-input.md gives one line on stderr, exit
code 2 and writes nothing; the table is what the CLI prints now."""

import pytest

from tests.bad_input_cases import CASES, DOC, argv, prepared, render, run, snapshot
from torchrl_sc.cli import main

#: what each case printed in this process (stderr line with <tmp>, exit code): the docs
#: table test reuses it instead of running every case a second time
PRINTED: dict[str, tuple[str, int]] = {}


@pytest.mark.parametrize("what, options", CASES, ids=[what for what, _ in CASES])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(what, options, tmp_path, capsys):
    with prepared(tmp_path):
        before = snapshot(tmp_path)
        code = main(argv(options, tmp_path))
        after = snapshot(tmp_path)
    out, err = capsys.readouterr()
    assert code == 2, (what, err)
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), err
    assert out == ""
    assert after == before  # no run folder, no file
    PRINTED[what] = (err.strip().replace(str(tmp_path), "<tmp>"), code)


def test_the_docs_table_is_what_the_cli_prints():
    rows = [(what, options, *(PRINTED.get(what) or reversed(run(options)))) for what, options in CASES]
    assert DOC.read_text() == render(rows), "docs/bad-input.md is stale: run python -m tests.bad_input_cases"
