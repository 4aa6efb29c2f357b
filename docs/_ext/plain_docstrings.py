"""Read newton_vbd's docstrings as they are written: plain text with reST roles and Google sections.

The docstrings are written to be read in an editor: formulas with ``|x|`` and ``‖x‖``, and
indented blocks (usage lines, equations, tables of names) after a paragraph, without reST's
``::``. reST would take ``|x|`` for a substitution and an indented block for a block quote
(or a definition list, or an error). This extension, run on every docstring autodoc reads:

* makes an indented block that follows a paragraph a literal block (as if the paragraph ended
  in ``::``), except in Google sections (``Args:``, ``Returns:``, ...), lists, fields and
  directives, whose indentation means what reST says;
* escapes ``|`` outside literals, and puts an escaped space after an inline literal that a
  letter or symbol follows directly (````n``²`` cells), so both read as written;
* then parses the Google sections with napoleon, except in the docstrings of attributes and
  properties: napoleon takes their first ``x: y`` for ``type: description``, and ours start with
  prose such as ``ε_v [m/s]: slip speeds below it ...``.
"""

from __future__ import annotations

import re

from sphinx.ext.napoleon import Config as NapoleonConfig
from sphinx.ext.napoleon.docstring import GoogleDocstring

NAPOLEON = NapoleonConfig(napoleon_google_docstring=True, napoleon_numpy_docstring=False, napoleon_use_rtype=False)

SECTION = re.compile(
    r"^(Args|Arguments|Parameters|Keyword Args|Keyword Arguments|Returns|Return|Raises|Yields|Yield|"
    r"Attributes|Example|Examples|Note|Notes|Warning|Warnings|See Also|Todo|References|Methods)\s*:\s*$"
)
"""A Google section header (napoleon's), whose indented body is napoleon's to read."""

STRUCTURE = re.compile(r"^([*+-]\s|\d+[.)]\s|#\.\s|:[^:]+:|\.\.\s|>>>)")
"""A list item, field, directive or doctest line: reST's indentation rules apply under it."""

ENDS_LITERAL = re.compile(r"^($|[\s.,;:!?)\]}'\"/\\\-–—])")
"""What may follow an inline literal's closing ````: reST does not end one before anything else."""


def indentation(line: str) -> int:
    return len(line) - len(line.lstrip())


def literalize(lines: list[str]) -> list[str]:
    """Make indented blocks after a paragraph literal blocks; escape the rest (see the module)."""
    out: list[str] = []
    literal_at = None  # indentation of the paragraph that opened the current literal block
    section_at = None  # indentation of the current Google section header
    previous = None  # the last non-blank line seen, as it was written
    for line in lines:
        if not line.strip():
            out.append(line)
            continue
        indent = indentation(line)
        if literal_at is not None and indent <= literal_at:
            literal_at = None
        if section_at is not None and indent <= section_at:
            section_at = None
        if literal_at is None and section_at is None and previous is not None:
            p_indent = indentation(previous)
            head = previous.strip()
            if indent > p_indent and not head.endswith("::") and not STRUCTURE.match(head):
                if not SECTION.match(head):
                    if out[-1].strip():
                        out.append("")
                    out.extend([" " * p_indent + "::", ""])
                    literal_at = p_indent
        if literal_at is None and section_at is None and SECTION.match(line.strip()):
            section_at = indent
        if literal_at is None:
            text = line if line.strip().startswith("..") else escape(line)
            out.append(text)
            if line.rstrip().endswith("::"):
                literal_at = indent
        else:
            out.append(line)
        previous = line
    return out


def escape(line: str) -> str:
    """``|`` escaped and inline literals closed, outside the inline literals of ``line``."""
    parts = re.split(r"(``[^`]+``)", line)
    for k in range(0, len(parts), 2):
        parts[k] = parts[k].replace("|", r"\|")
        if k > 0 and not ENDS_LITERAL.match(parts[k]):
            parts[k] = "\\ " + parts[k]
    return "".join(parts)


def process_docstring(app, what, name, obj, options, lines):
    lines[:] = literalize(lines)
    if what in ("attribute", "data", "property"):
        return
    lines[:] = GoogleDocstring(lines, NAPOLEON, app, what, name, obj, options).lines()


def setup(app):
    app.setup_extension("sphinx.ext.autodoc")
    app.connect("autodoc-process-docstring", process_docstring)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
