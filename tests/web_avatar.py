"""The tiny baked avatar of the browser-path tests (tests/test_web_*.py), made once a session:
the tiny trained avatar (tests/tiny_avatar.py) baked on a 24^3 grid with a few distillation
steps, about 25 s on 2 CPU cores; and the two avatars the page tests render from it."""

from __future__ import annotations

import copy

import pytest


@pytest.fixture(scope="session")
def web_baked(tmp_path_factory):
    """The baked checkpoint's path."""
    from tests.tiny_avatar import bake_tiny, train_tiny_avatar

    root = tmp_path_factory.mktemp("web")
    bake_tiny(train_tiny_avatar(root), root / "baked.pt")
    return root / "baked.pt"


def avatar_variants(path):
    """Two avatars from the tiny bake (:func:`rigid_and_deformed`), both made denser (the
    tiny bake is barely trained) so the views hold opaque, early-terminating rays."""
    import torch

    from framework.rendering.avatar import load_avatar

    base = load_avatar(path)
    with torch.no_grad():
        base.graph.field.density_table[1:] += 4.0
    return rigid_and_deformed(base)


def rigid_and_deformed(base):
    """``rigid`` (``base`` with the identity deformer) and ``deformed`` (a copy whose dq_grid
    output layer is given weights that move the head by millimetres to a grid cell)."""
    import torch

    from plugins.deformers.none import NoDeformer

    rigid, deformed = base, copy.deepcopy(base)
    rigid.graph.deformer = NoDeformer(NoDeformer.Config(name="none"))
    out = deformed.graph.deformer.mlp.out
    with torch.no_grad():
        out.weight.copy_(torch.randn(out.weight.shape, generator=torch.Generator()
                                     .manual_seed(0)) * 0.1)
    return {"rigid": rigid, "deformed": deformed}


def signed_table(avatar, root, names, **export):
    """A table folder (server.read_table): ``avatar``'s web package under each name, signed by
    a fresh Ed25519 key per name; returns ``{name: private key}``."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from framework.inference.web.package import export_web
    from framework.inference.web.provenance import consent_record

    keys = {name: Ed25519PrivateKey.generate() for name in names}
    for name, key in keys.items():
        export_web(avatar, root / name, consent_record(key, name, __file__), key.sign, **export)
    return keys
