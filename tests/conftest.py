import os

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("RERUN_ANALYTICS", "false")



@pytest.fixture
def write_tree(tmp_path):
    """Write JSON text (or a dict) to a file and return its path."""
    import json

    def write(content, name="tree.json"):
        path = tmp_path / name
        path.write_text(content if isinstance(content, str) else json.dumps(content))
        return path

    return write


@pytest.fixture
def track_envs(monkeypatch):
    """``track_envs(module)`` patches ``module.make_env``; returns the list of the envs it made,
    each with a ``closed`` flag that its ``close()`` sets."""

    def track(module):
        made = []
        real = module.make_env

        def make(*args, **kwargs):
            env = real(*args, **kwargs)
            env.closed = False
            close = env.close
            monkeypatch.setattr(env, "close", lambda: (setattr(env, "closed", True), close()))
            made.append(env)
            return env

        monkeypatch.setattr(module, "make_env", make)
        return made

    return track
