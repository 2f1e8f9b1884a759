"""`<run>/.auth_token` (issue 32 item 5): a fresh regular file of mode 0600, created with
O_EXCL | O_NOFOLLOW: a link planted under its name is removed, its target never written; an
earlier run's file is replaced."""

from __future__ import annotations

import os
import stat

from services.run.launcher import write_run_token


def test_the_token_file_is_new_private_and_never_written_through_a_link(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("someone else's file")
    run = tmp_path / "run"
    run.mkdir()
    (run / ".auth_token").symlink_to(victim)
    old_umask = os.umask(0)  # the mode must not depend on the caller's umask
    try:
        path = write_run_token(run, "token-1")
    finally:
        os.umask(old_umask)
    st = os.lstat(path)
    assert stat.S_ISREG(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o600
    assert path.read_text() == "token-1" and victim.read_text() == "someone else's file"
    os.chmod(path, 0o644)  # an earlier run's file, whatever became of it, is replaced
    path = write_run_token(run, "token-2")
    assert path.read_text() == "token-2" and stat.S_IMODE(os.lstat(path).st_mode) == 0o600
