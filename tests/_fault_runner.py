"""Runs ``sdec-trl`` and SIGKILLs itself at a chosen point (used by tests/test_faults.py).

Usage: ``python tests/_fault_runner.py WHERE:N -- ARGS...``, WHERE one of

- ``collect``: at the N-th environment step (training collection or evaluation rollouts);
- ``update``: at the N-th gradient update;
- ``checkpoint``: half-way through writing the N-th checkpoint (half the bytes on disk).

A point never reached lets the command finish normally.
"""

import io
import os
import signal
import sys


def _kill():
    sys.stdout.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def _after(n, fn):
    calls = [0]

    def wrapped(*args, **kwargs):
        calls[0] += 1
        if calls[0] == n:
            _kill()
        return fn(*args, **kwargs)

    return wrapped


def main(argv):
    where, n = argv[0].split(":")
    n = int(n)
    args = argv[argv.index("--") + 1 :]
    from sdec_trl.envs import ControlEnv
    from sdec_trl.training import checkpoint
    from sdec_trl.training.fused_update import FusedUpdate

    if where == "collect":
        ControlEnv._step = _after(n, ControlEnv._step)
    elif where == "update":
        FusedUpdate.__call__ = _after(n, FusedUpdate.__call__)
    elif where == "checkpoint":
        real_save = checkpoint.torch.save
        calls = [0]

        def save(obj, fh, *a, **k):
            calls[0] += 1
            if calls[0] != n:
                return real_save(obj, fh, *a, **k)
            buf = io.BytesIO()
            real_save(obj, buf, *a, **k)
            fh.write(buf.getvalue()[: len(buf.getvalue()) // 2])
            fh.flush()
            _kill()

        checkpoint.torch.save = save
    else:
        raise SystemExit(f"unknown kill point {where!r}")
    from sdec_trl.cli import main as cli

    return cli(args)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
