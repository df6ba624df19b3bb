"""Running a command under a pseudo-terminal, for the tests of what the CLIs print on a tty."""

import os
import pty
import subprocess
from collections.abc import Sequence


def run_in_terminal(command: Sequence[str], env: dict[str, str]) -> tuple[int, str]:
    """
    Run ``command`` with its stdout and stderr on a new pseudo-terminal and read everything it writes there.

    :return: the exit status and the decoded output
    """
    master, slave = pty.openpty()
    process = subprocess.Popen(list(command), stdout=slave, stderr=slave, env=env)
    os.close(slave)
    output = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        output += chunk
    os.close(master)
    return process.wait(), output.decode(errors="replace")
