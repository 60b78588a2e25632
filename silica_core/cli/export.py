"""``silica export SRC OUT``: write a checkpoint trained here in the paper authors' release layout
(``model_index.json`` naming ``SILICA``), which their code and every tool built for it load; this service loads
it back as the ``silica`` family's release layout, with the same weights bit for bit
(:func:`silica_core.model.factory.export_release`)."""

from __future__ import annotations


def configure(p):
    p.add_argument("source", help="this project's checkpoint (a folder with silica.json), or 'default'")
    p.add_argument("out", help="output directory (new or empty)")
    p.add_argument("--layout", choices=["silica-release"], default="silica-release",
                   help="the layout to write (the release's is the one other layout this project writes)")


def run(args) -> int:
    from silica_core.model.factory import export_release

    print(export_release(None if args.source == "default" else args.source, args.out))
    return 0
