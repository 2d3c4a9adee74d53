"""Text from data (index.json titles and descriptions, scenario ids, folder names, error
messages) goes into viser markdown panels: it must never make the browser fetch anything.

* :func:`safe_markdown` keeps a description's markdown (bold, lists, links) but removes images
  (``![alt](url)``, ``![alt][ref]``, reference definitions) and escapes raw HTML (``<img>``,
  ``<iframe>``, autolinks), so nothing loads without a click;
* :func:`md_text` shows any string as plain text (markdown characters escaped);
* :func:`md_code` shows it as an inline code span (ids, paths).
"""

from __future__ import annotations

import html
import re

_IMG_INLINE = re.compile(r"!\[([^\]]*)\]\([^)]*\)?")
_IMG_REF = re.compile(r"!\[([^\]]*)\]\[[^\]]*\]")
_REF_DEF = re.compile(r"(?m)^[ \t]{0,3}\[[^\]]+\]:[ \t]*\S.*$")
_MD_SPECIAL = re.compile(r"([\\`*_\[\]!|~#])")


def _clean(text: object) -> str:
    return str(text).replace("\x00", "").replace("\r", "")


def safe_markdown(text: object) -> str:
    """Markdown without images or raw HTML (see the module doc)."""
    t = html.escape(_clean(text), quote=False)  # <tag>, <http://autolink>, &entities: shown as text
    prev = None
    while prev != t:  # nested / repeated images
        prev = t
        t = _IMG_INLINE.sub(lambda m: m.group(1), t)
        t = _IMG_REF.sub(lambda m: m.group(1), t)
    t = _REF_DEF.sub("", t)
    return t.replace("![", "!\\[")  # whatever is left can no longer open an image


def md_text(text: object) -> str:
    """``text`` shown literally in markdown (no formatting, no links, no images, no HTML)."""
    return _MD_SPECIAL.sub(r"\\\1", html.escape(_clean(text), quote=False))


def md_code(text: object) -> str:
    """``text`` as an inline code span (code spans render no markdown and no HTML)."""
    t = _clean(text).replace("\n", " ").replace("`", "'")
    return f"`{t}`"
