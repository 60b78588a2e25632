"""Draw docs/architecture.svg from docs/architecture.md's rules table (matplotlib).

    python scripts/architecture_picture.py [--out docs/architecture.svg]

Left: the rooms, in their distributions, and the imports the table allows (each room's arrows to the rooms
it may import, less those another allowed path already implies: the picture keeps the layering readable).
Right: one request's path through the rooms. The SVG carries the table's hash (``rules-sha256``);
tests/test_architecture.py fails when the table changed after the picture was drawn.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from test_architecture import RULES, rules_text  # noqa: E402  (the test's own reading of the table)

#: where each drawn room sits (x, y of its centre); package rooms (``app``, ``silica_core``, ...) are not drawn
PLACES = {
    "silica_protocol.errors": (1.3, 0.7), "silica_protocol.jit": (3.4, 0.7), "silica_protocol.maths": (2.3, 1.7),
    "silica_protocol.wire": (5.4, 1.7), "silica_protocol.ros": (8.2, 1.7),
    "silica_core.model": (1.0, 3.5), "silica_core.datasets": (3.1, 3.5), "silica_core.evaluation": (3.1, 4.5),
    "silica_core.training": (1.0, 4.5), "silica_core.local_backend": (4.3, 5.5), "silica_core.cli": (1.9, 5.5),
    "silica_client": (7.0, 3.6), "silica_client.ros": (8.8, 4.9),
    "app.settings": (0.9, 7.0), "app.errors": (2.3, 7.0), "app.metrics": (3.9, 7.0), "app.scheduler": (5.9, 7.0),
    "app.admission": (7.6, 7.4), "app.http": (1.2, 8.1), "app.runtime": (3.4, 8.1), "app.service": (5.9, 8.1),
    "app.session": (8.6, 8.4), "app.cli": (1.2, 9.3), "app.main": (3.4, 9.3), "app.routes": (5.9, 9.3),
    "silica_harness": (10.7, 9.3),
}
#: distribution -> (fill colour, its package, its band: x0, y0, x1, y1)
GROUPS = {
    "silica-protocol": ("#dce9f5", "silica_protocol", (0.2, 0.2, 9.8, 2.3)),
    "silica (the model)": ("#f6e9d7", "silica_core", (0.2, 3.0, 5.0, 6.0)),
    "silica-client": ("#e3f1de", "silica_client", (5.6, 3.0, 9.8, 6.0)),
    "silica (the service)": ("#f3dede", "app", (0.2, 6.5, 9.8, 9.9)),
    "silica-harness\n(tests only)": ("#ececec", "silica_harness", (10.0, 8.6, 11.4, 9.9)),
}
#: where a group's arrows to another group run: (group, package it may import) -> ((x, y) from, (x, y) to)
GROUP_ARROWS = {
    ("silica_core", "silica_protocol"): ((0.5, 3.0), (0.5, 2.3)),
    ("silica_client", "silica_protocol"): ((9.5, 3.0), (9.5, 2.3)),
    ("app", "silica_protocol"): ((5.3, 6.5), (5.3, 2.3)),
    ("silica_harness", "app"): ((10.3, 8.6), (9.8, 8.0)),
}

#: one request's path: (room, what happens there)
PATH = [
    ("silica_client.sdk", "predict(**options): PredictFields checks them; multipart, Accept"),
    ("app.http.connection / .middleware", "timeouts, caps, half-close; request id, body limit"),
    ("app.routes.predict", "PredictFields.parse(fields).with_deadline(): the request, one object"),
    ("app.service.admit (app.admission)", "room for the image's pixels, or wait, or 503"),
    ("app.service.decode (CPU pool)", "options.outputs_for(depth, model): the rules; codecs; prepare"),
    ("app.scheduler", "a batch of its shape in its lane, or 504 at its deadline"),
    ("silica_core.model (model thread)", "pipeline.forward: one U-Net step for the batch"),
    ("app.service.finish (CPU pool)", "pipeline.finish(mask_threshold); maths.process_frame; encode_output"),
    ("silica_protocol.wire.result", "ResultDocument -> encode_result (JSON, msgpack, SLC1)"),
    ("silica_client.results", "decode_result, ResultDocument.parse -> PredictResult"),
]


def _package(room: str) -> str:
    return room.split(".")[0]


def edges() -> tuple[list[tuple[str, str]], dict[tuple[str, str], list[str]]]:
    """The table's imports as the picture draws them: room-to-room arrows for the rooms a row names (less
    those another such path implies), and, for ``X.*`` entries, one arrow between the two distributions'
    bands, with the rooms that may."""
    drawn = [r for r in RULES if r in PLACES]
    direct = {r: {n for n in RULES[r]["may"] if n in PLACES and n != r} for r in drawn}
    wide: dict[tuple[str, str], list[str]] = {}
    for r in drawn:
        for n in RULES[r]["may"]:
            if n.endswith(".*") and _package(n) != _package(r):
                wide.setdefault((_package(r), _package(n)), []).append(r)

    def reach(room: str, seen: set) -> set:
        for t in direct[room]:
            if t not in seen:
                seen.add(t)
                reach(t, seen)
        return seen

    arrows = sorted((a, b) for a in drawn for b in direct[a] if not any(b in reach(c, {c}) for c in direct[a] - {b}))
    return arrows, wide


def draw(out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    matplotlib.rcParams.update({"svg.hashsalt": "silica", "svg.fonttype": "none", "font.size": 7})
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

    fig, (left, right) = plt.subplots(1, 2, figsize=(16, 8.6), gridspec_kw={"width_ratios": [1.3, 1]})
    left.set_xlim(0, 11.6)
    right.set_xlim(-0.3, 10.3)
    for ax in (left, right):
        ax.set_ylim(0, 10.5)
        ax.axis("off")
    left.set_title("the rooms and the imports docs/architecture.md allows (an arrow: may import)", fontsize=9)
    for label, (fill, _, (x0, y0, x1, y1)) in GROUPS.items():
        left.add_patch(FancyBboxPatch((x0, y0), x1 - x0, y1 - y0, boxstyle="round,pad=0.04", fc=fill, ec="none",
                                      zorder=0))
        left.text(x1 - 0.08, y1 - 0.1, label, fontsize=7.5, style="italic", color="#555", ha="right", va="top")
    arrows, wide = edges()
    for a, b in arrows:
        (xa, ya), (xb, yb) = PLACES[a], PLACES[b]
        across = abs(xb - xa) / max(1e-9, ((xb - xa) ** 2 + (yb - ya) ** 2) ** 0.5)  # 1: horizontal
        shrink = 11 + 26 * across ** 4  # a box is wider than it is high: stop at its side, not behind it
        left.add_patch(FancyArrowPatch(PLACES[a], PLACES[b], arrowstyle="-|>", mutation_scale=11, lw=0.7,
                                       color="#555555", shrinkA=shrink, shrinkB=shrink, zorder=2,
                                       connectionstyle="arc3,rad=0.06"))
    for (src, dst), rooms in sorted(wide.items()):
        if (src, dst) not in GROUP_ARROWS:
            continue
        start, end = GROUP_ARROWS[(src, dst)]
        left.add_patch(FancyArrowPatch(start, end, arrowstyle="simple,head_width=6,head_length=6", lw=0,
                                       color="#8aa4c2", mutation_scale=1.6, zorder=1))
        who = "every room" if len(rooms) == len([r for r in PLACES if _package(r) == src]) else \
            ", ".join(r.split(".", 1)[-1] for r in rooms)
        label = "the harness: any room" if src == "silica_harness" else f"{who}: {dst}.*"
        left.text((start[0] + end[0]) / 2 + 0.08, (start[1] + end[1]) / 2, label, fontsize=6.3,
                  color="#3d5a80", rotation=90 if start[0] == end[0] else 0, va="center", ha="left")
    left.text(1.9, 6.05, "core.cli may import every silica_core room", fontsize=6.3, color="#7a5a2a", ha="center",
              va="bottom")
    for r, (x, y) in PLACES.items():
        name = r.replace("silica_protocol.", "protocol.").replace("silica_core.", "core.")
        left.text(x, y, name, ha="center", va="center", fontsize=7, zorder=3,
                  bbox={"boxstyle": "round,pad=0.3", "fc": "white", "ec": "#444", "lw": 0.7})
    right.set_title("one request's path (POST /v1/predict; the stream shares it from admission on)", fontsize=9)
    step = 10.0 / len(PATH)
    for i, (room, what) in enumerate(PATH):
        y = 10.1 - i * step
        right.text(0.2, y, f"{i + 1}. {room}", fontsize=7.5, weight="bold", va="center",
                   bbox={"boxstyle": "round,pad=0.3", "fc": "white", "ec": "#444", "lw": 0.7})
        right.text(0.55, y - 0.38, what, fontsize=7, va="center", color="#333")
        if i:
            right.add_patch(FancyArrowPatch((0.3, y + step - 0.22), (0.3, y + 0.22), arrowstyle="-|>",
                                            mutation_scale=8, lw=0.7, color="#7a7a7a"))
    right.text(6.4, 5.6, "WS /v1/stream: app.routes.stream takes\nStreamConfig.parse(config) (the same fields\n"
               "and rules), app.session runs each frame\nthrough steps 4 to 9 (latest wins in its\n"
               "lane); with edge_fusion, silica_client.edge\nruns protocol.maths on the robot and\n"
               "builds an EdgeResult", fontsize=7, va="center", color="#333",
               bbox={"boxstyle": "round,pad=0.4", "fc": "#f7f7f7", "ec": "#bbb", "lw": 0.6})
    digest = hashlib.sha256(rules_text().encode()).hexdigest()[:16]
    fig.tight_layout()
    fig.savefig(out, format=out.suffix.lstrip(".") or "svg", dpi=110,
                metadata={"Title": "SILICA: rooms, rules and one request's path", "Description": f"rules-sha256: {digest}",
                          "Date": None} if out.suffix == ".svg" else None)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=REPO / "docs" / "architecture.svg", help=".svg (or .png, to look at)")
    args = p.parse_args(argv)
    draw(args.out)
    arrows, wide = edges()
    print(f"wrote {args.out} ({len(arrows)} room arrows, {len(wide)} between distributions)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
