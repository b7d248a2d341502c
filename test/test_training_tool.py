"""The shell the training tools share: refused input is one error line and exit status 2."""

from __future__ import annotations

import argparse

from forestlpr_ros.errors import BadDataset
from forestlpr_ros.training import tool


def test_run_tool_reports_the_result_or_one_error_line(capsys):
    reported = []
    assert tool.run_tool(lambda: {'a': 1}, reported.append) == 0
    assert reported == [{'a': 1}]

    def refused() -> None:
        raise BadDataset('no sequences under x')

    assert tool.run_tool(refused, reported.append) == tool.REFUSED == 2
    assert reported == [{'a': 1}]
    assert capsys.readouterr().err == 'error: no sequences under x\n'
    tool.print_result({'b': [1, 2]})
    assert capsys.readouterr().out.startswith('{\n "b": [')


def test_threads_option_defaults_to_torchs_own():
    import torch

    parser = argparse.ArgumentParser()
    tool.add_threads_option(parser)
    before = torch.get_num_threads()
    tool.use_threads(parser.parse_args([]).threads)
    assert torch.get_num_threads() == before
    tool.use_threads(parser.parse_args(['--threads', '1']).threads)
    assert torch.get_num_threads() == 1
    torch.set_num_threads(before)


def test_a_tool_given_an_empty_dataset_says_so_instead_of_a_traceback(tmp_path, capsys):
    from forestlpr_ros.training.yaw import main

    assert main(['--dataset', str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith('error: ')
