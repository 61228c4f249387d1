"""``fgcloud.runner.execute``: a command over its inputs, without the CLI."""

from __future__ import annotations

import pytest

from fgcloud.errors import InputError, OptionError
from fgcloud.runner.execute import BatchOptions, Feedback, execute, expand_inputs, names_folder
from tests.conftest import FIXTURES

SMALL = FIXTURES / "warsaw_small.las"


def test_one_input_is_one_cloud_and_says_nothing(capsys):
    seen = {}

    def single(clouds, progress, merge):
        seen.update(names=[c.name for c in clouds], progress=progress, merge=merge)
        return "report"

    assert execute("x", [], BatchOptions(inputs=[str(SMALL)], output="-"), single) == "report"
    assert seen["progress"] is None and seen["merge"] is False and len(seen["names"]) == 1
    assert capsys.readouterr().err == ""


def test_the_refusals_come_before_any_reading():
    lines = []
    for options, message in [(BatchOptions(inputs=[str(SMALL)], output=" "), "an empty output path"),
                             (BatchOptions(inputs=[str(SMALL)], output="o.las", resume=True), "--resume applies"),
                             (BatchOptions(inputs=[str(SMALL)], output="o.las", executor="dask"), "--executor dask"),
                             (BatchOptions(inputs=[str(SMALL), str(SMALL)], output="-"), "-o -: a catalog")]:
        with pytest.raises(OptionError, match=message):
            execute("x", [], options, lambda *a: pytest.fail("ran"), Feedback(say=lines.append))
    assert lines == []


def test_folders_and_globs(tmp_path):
    assert expand_inputs([str(FIXTURES / "warsaw_small.la?")]) == [str(SMALL)]
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "a.laz").write_bytes(b"")
    with pytest.raises(InputError, match="subfolders are not searched"):
        expand_inputs([str(tmp_path)])
    assert expand_inputs([str(tmp_path / "sub")]) == [str(tmp_path / "sub" / "a.laz")]
    assert names_folder(str(tmp_path)) and names_folder("new/") and not names_folder("-")
    assert not names_folder(str(tmp_path / "o.las"))
