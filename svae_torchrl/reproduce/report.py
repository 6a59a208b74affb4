"""The one-page report in a single HTML file that opens from disk, in reading order: the headline (verdict and
key numbers against their baselines), the figure, the videos, the tables, then the notes (datasets, run times).

Assets are embedded as base64 data URIs while their total size is under ``embed_limit_mb``, so the page is one
self-contained file; above it they are copied to ``out_dir/assets/`` and referenced relatively (the page then
needs that folder beside it). Either way no server is needed.
"""

from __future__ import annotations

import base64
import os
from collections.abc import Mapping, Sequence
from html import escape
from pathlib import Path
from typing import Protocol

from svae_torchrl.safe_files import atomic_write_bytes, atomic_write_text

__all__ = ["write_report"]

_MIME = {".png": "image/png", ".mp4": "video/mp4", ".webm": "video/webm"}
_STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em; color: #222; }
img, video { max-width: 100%; }
table.summary { border-collapse: collapse; font-size: 0.9em; }
table.summary th, table.summary td { border: 1px solid #bbb; padding: 0.3em 0.6em; text-align: left; }
table.summary th { background: #eee; }
p.reading { font-weight: bold; }
figure { margin: 1.5em 0; }
"""


class HtmlTable(Protocol):
    """Anything with an HTML rendering, such as :class:`svae_torchrl.reproduce.figures.Summary`."""

    def to_html(self) -> str: ...


def _mime(path: Path) -> str:
    try:
        return _MIME[path.suffix.lower()]
    except KeyError:
        raise ValueError(f"{path}: unsupported asset type {path.suffix!r}; expected one of {sorted(_MIME)}") from None


def _source(path: Path, out_dir: Path, embed: bool) -> str:
    """A data URI of the file, or its path relative to the page (copied into ``assets/`` if outside)."""
    if embed:
        return f"data:{_mime(path)};base64," + base64.b64encode(path.read_bytes()).decode("ascii")
    if not path.resolve().is_relative_to(out_dir.resolve()):
        target = out_dir / "assets" / path.name
        target.parent.mkdir(exist_ok=True)
        atomic_write_bytes(target, path.read_bytes())  # never through a link already at the target
        path = target
    return escape(path.resolve().relative_to(out_dir.resolve()).as_posix())


def write_report(
    out_dir: str | os.PathLike,
    figure_png: str | os.PathLike,
    table: HtmlTable | str,
    videos: Mapping[str, str | os.PathLike],
    notes: str | Sequence[str],
    *,
    headline: str = "",
    extra_figures: Mapping[str, str | os.PathLike] | None = None,
    title: str = "Compositional skill embeddings: reproduction report",
    embed_limit_mb: float = 64.0,
) -> Path:
    """Write ``out_dir/report.html``; returns its path.

    ``table`` is an object with ``to_html()`` (a :class:`~svae_torchrl.reproduce.figures.Summary`) or ready HTML;
    ``videos`` maps a caption to a video file (mp4 or webm); ``headline`` is ready HTML that opens the page;
    ``notes`` is plain text, one string per paragraph (blank lines split a single string into paragraphs), last;
    ``extra_figures`` maps a caption to a PNG shown after the figure.
    """
    out_dir = Path(out_dir)
    extra_figures = extra_figures or {}
    assets = [Path(figure_png), *(Path(f) for f in extra_figures.values())] + [Path(v) for v in videos.values()]
    for path in assets:
        if not path.is_file():
            raise FileNotFoundError(f"report asset {path} does not exist")
        _mime(path)
    out_dir.mkdir(parents=True, exist_ok=True)
    embed = sum(p.stat().st_size for p in assets) <= embed_limit_mb * 2**20

    paragraphs = [p.strip() for p in notes.split("\n\n")] if isinstance(notes, str) else [p.strip() for p in notes]
    table_html = table if isinstance(table, str) else table.to_html()
    video_html = "\n".join(
        f'<figure><video controls loop muted playsinline preload="auto" src="{_source(Path(path), out_dir, embed)}">'
        f"</video><figcaption>{escape(caption)}</figcaption></figure>"
        for caption, path in videos.items()
    )
    notes_html = "\n".join(f"<p>{escape(p)}</p>" for p in paragraphs if p)
    figure_src = _source(Path(figure_png), out_dir, embed)
    extra_html = "\n".join(f'<figure><img alt="{escape(caption)}" src="{_source(Path(path), out_dir, embed)}">'
                           f"<figcaption>{escape(caption)}</figcaption></figure>"
                           for caption, path in extra_figures.items())
    page = f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{escape(title)}</title>
<style>{_STYLE}</style>
</head>
<body>
<h1>{escape(title)}</h1>
{headline}
<h2>Held-out generation error over training (Figure 3)</h2>
<figure><img id="figure" alt="held-out generation error over training iterations" src="{figure_src}"></figure>
{extra_html}
<h2>Videos</h2>
{video_html}
<h2>Tables</h2>
{table_html}
<h2>Notes</h2>
{notes_html}
</body>
</html>
"""
    path = out_dir / "report.html"
    atomic_write_text(path, page)
    return path
