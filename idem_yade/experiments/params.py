"""The set-ups' parameters documented from one source: the comments of their dataclass fields.

Contract: every field of a set-up dataclass is written ``name: type = default  # unit: meaning``
(``—`` for a dimensionless number, a word or a switch). :func:`field_docs` reads those
comments from the source (``inspect`` + ``tokenize``, through the class and its bases, the
most derived comment winning), so that a new field documented the same way shows up in
the ``idem-yade run EXPERIMENT --help`` list, in the YADE scripts' ``--help`` and in the
docs without another edit. :func:`parameter_table` formats them.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import io
import textwrap
import tokenize

__all__ = ["ParamDoc", "field_docs", "parameter_table", "format_default", "format_rows", "split_doc"]


@dataclasses.dataclass(frozen=True)
class ParamDoc:
    """One documented parameter of a set-up.

    Attributes
    ----------
    name : str
    default : object
        The field's default (its ``default_factory()`` for a factory).
    unit : str
        SI unit, ``—`` for a dimensionless number, a word or a switch ("" when undocumented).
    meaning : str
        What it is ("" when undocumented).
    owner : str
        The class whose comment documents it.
    """

    name: str
    default: object
    unit: str
    meaning: str
    owner: str


def _class_comments(cls):
    """``{field name: comment text}`` of the annotated assignments in ``cls``'s own body."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    comments = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments.setdefault(tok.start[0], tok.string.lstrip("#").strip())
    tree = ast.parse(source)
    body = next(n for n in tree.body if isinstance(n, ast.ClassDef)).body
    out = {}
    for node in body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            # the comment on the field's last line (a default may span lines)
            for line in range(node.end_lineno, node.lineno - 1, -1):
                if line in comments:
                    out[node.target.id] = comments[line]
                    break
    return out


def split_doc(comment):
    """``"unit: meaning"`` → ``(unit, meaning)``; without a colon the whole is the meaning, no unit."""
    unit, sep, meaning = comment.partition(":")
    if not sep or not unit.strip() or len(unit) > 24:
        return "", comment.strip()
    return unit.strip(), meaning.strip()


@functools.lru_cache(maxsize=None)
def _docs(cls):
    found = {}
    for klass in reversed(cls.__mro__):  # bases first: a subclass's comment replaces its base's
        if dataclasses.is_dataclass(klass):
            for name, text in _class_comments(klass).items():
                found[name] = (text, klass.__name__)
    out = {}
    for f in dataclasses.fields(cls):
        if f.name == "name":
            continue
        text, owner = found.get(f.name, ("", ""))
        unit, meaning = split_doc(text)
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        out[f.name] = ParamDoc(f.name, default, unit, meaning, owner)
    return out


def field_docs(setup):
    """``{parameter name: ParamDoc}`` of a set-up class (or instance), in field order (``name`` left out).

    The unit and meaning come from the field's comment ``# unit: meaning``, in the class
    that last declares it with a comment (a subclass's comment replaces its base's).
    """
    cls = setup if isinstance(setup, type) else type(setup)
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"field_docs needs a set-up dataclass, got {setup!r}")
    return dict(_docs(cls))


def format_default(value):
    """A default as typed on a command line: ``45e6`` → ``45000000``, None → ``none``, tuples space-separated."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return " ".join(format_default(v) for v in value) if value else "''"
    if isinstance(value, str):
        return value if value else "''"
    return str(value)


def format_rows(rows, *, width=100, indent=2):
    """``(name, default text, unit, meaning)`` rows as aligned text lines, the meanings wrapped to ``width``."""
    rows = list(rows)
    name_w = max(len(r[0]) for r in rows) + 2
    default_w = min(max(len(r[1]) for r in rows), 14) + 2
    unit_w = min(max(len(r[2]) for r in rows), 10) + 2
    lead = indent + name_w + default_w + unit_w
    lines = [" " * indent + f"{'NAME':<{name_w}}{'DEFAULT':<{default_w}}{'UNIT':<{unit_w}}MEANING"]
    for name, default, unit, meaning in rows:
        first = " " * indent + (name + " ").ljust(name_w) + (default + " ").ljust(default_w) + \
            ((unit or "?") + " ").ljust(unit_w)
        if len(first) > lead:  # a long default or unit: the meaning goes under it
            lines.append(first.rstrip())
            first = " " * lead
        wrapped = textwrap.wrap(meaning or "(undocumented)", max(width - lead, 30), break_long_words=False,
                                break_on_hyphens=False) or [""]
        lines.append(first + wrapped[0])
        lines += [" " * lead + w for w in wrapped[1:]]
    return lines


def parameter_table(setup, *, width=100, indent=2):
    """The parameters of a set-up as text lines: name, default, unit and meaning, wrapped to ``width``."""
    rows = [(d.name, format_default(d.default), d.unit, d.meaning) for d in field_docs(setup).values()]
    return format_rows(rows, width=width, indent=indent)
