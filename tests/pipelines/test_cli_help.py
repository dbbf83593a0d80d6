"""The CLI's commands that hand their arguments to a module's own tool show that tool's options."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize("command, option", [
    ("train-gpt", "--commavq"), ("eval-gpt", "--ckpt"), ("train-tokenizer", "--frames"),
    ("eval-tokenizer", "--checkpoint"), ("train-segmenter", "--heldout"),
])
def test_passthrough_help_lists_the_tools_options(command, option, capsys):
    from typer.testing import CliRunner

    from pipelines.cli import app

    for flag in ("--help", "--help-tool"):
        r = CliRunner().invoke(app, [command, flag])
        text = r.output + capsys.readouterr().out
        assert r.exit_code == 0 and option in text and "usage:" in text, (command, flag, text[-300:])
