"""mkdocs hook: pages generated from the code, so that they cannot drift from it.

- A page containing the line `<!-- cli-reference -->` gets it replaced by one section
  per command (usage, arguments, options, defaults), generated from the argparse parser
  the `kitejax` command itself uses.
- A line `<!-- api: kitejax.physics -->` becomes one mkdocstrings entry per public name
  that subpackage exports, in the order its `__init__.py` imports them, rendered at the
  defining module's path (where the docstrings' cross-references point) with anchors
  at the public paths (`kitejax.physics.Name`, `kitejax.Name`).
  `<!-- api: kitejax -->` lists the top-level names no subpackage exports.
"""

from __future__ import annotations

import argparse
import importlib
import re
import types

MARKER = "<!-- cli-reference -->"
API_RE = re.compile(r"^<!-- api: ([A-Za-z0-9_.]+) -->$", re.MULTILINE)
SUBPACKAGES = ("physics", "systems", "analysis", "config", "logs", "identify")


# --- command line -------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    from kitejax.cli._main import _build_parser

    return _build_parser()


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _help_of(parser: argparse.ArgumentParser, name: str) -> str:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                if choice.dest == name:
                    return choice.help or ""
    return ""


def _argument_name(action: argparse.Action) -> str:
    if not action.option_strings:
        name = f"`{action.metavar or action.dest}`"
        return name + (" (one or more)" if action.nargs in ("+", "*") else "")
    name = ", ".join(f"`{s}`" for s in action.option_strings)
    if action.nargs == 0:
        return name
    metavar = action.metavar or action.dest.upper()
    if isinstance(metavar, tuple):
        return name + f" `{' '.join(metavar)}`"
    if action.nargs in ("+", "*"):
        metavar += " ..."
    elif isinstance(action.nargs, int) and action.nargs > 1:
        metavar = " ".join([metavar] * action.nargs)
    return name + f" `{metavar}`"


def _option_row(action: argparse.Action) -> str:
    text = (action.help or "").replace("|", "\\|").replace("\n", " ").strip()
    text = text.replace("<", "&lt;").replace(">", "&gt;")
    if text and not text.endswith((".", "?", "!")):
        text += "."
    if action.choices is not None:
        text += " Choices: " + ", ".join(f"`{c}`" for c in action.choices) + "."
    default = action.default
    if (
        action.option_strings
        and action.nargs != 0
        and default not in (None, "==SUPPRESS==")
    ):
        text += f" Default: `{default}`."
    if action.option_strings and getattr(action, "required", False):
        text += " Required."
    return f"| {_argument_name(action)} | {text.strip()} |"


def _usage(parser: argparse.ArgumentParser) -> str:
    usage = parser.format_usage().strip()
    if usage.startswith("usage: "):
        usage = usage[len("usage: ") :]
    return " ".join(usage.split())


def cli_reference() -> str:
    """The command-line reference as markdown, from the `kitejax` parser."""
    parser = _parser()
    out = [f"```text\n{_usage(parser)}\n```", ""]
    if parser.epilog:
        out += [f"```text\n{parser.epilog}\n```", ""]
    for name, sub in _subparsers(parser).items():
        out += [f"### `kitejax {name}`", ""]
        summary = _help_of(parser, name)
        if summary:
            out += [summary[0].upper() + summary[1:] + ".", ""]
        if sub.description:
            out += [sub.description, ""]
        out += [f"```text\n{_usage(sub)}\n```", ""]
        rows = [a for a in sub._actions if not isinstance(a, argparse._HelpAction)]
        if rows:
            out += ["| argument | meaning |", "|---|---|"]
            out += [_option_row(a) for a in rows]
            out.append("")
        if sub.epilog:  # the examples and exit codes of its --help
            out += [f"```text\n{sub.epilog}\n```", ""]
    return "\n".join(out)


# --- API reference ------------------------------------------------------------------
def public_names(module_name: str) -> list[str]:
    """The public names a kitejax (sub)package exports, in import order: classes and
    functions defined in kitejax, and upper-case constants."""
    module = importlib.import_module(module_name)
    names = getattr(module, "__all__", None) or list(vars(module))
    out = []
    for name in names:
        if name.startswith("_"):
            continue
        obj = getattr(module, name)
        if isinstance(obj, types.ModuleType):
            continue
        if isinstance(obj, type) or callable(obj):
            if not getattr(obj, "__module__", "").startswith("kitejax"):
                continue
        elif not name.isupper():
            continue
        out.append(name)
    return out


def _top_level_only() -> list[str]:
    """Names the top-level `kitejax` exports that no subpackage exports."""
    import kitejax

    seen = set()
    for sub in SUBPACKAGES:
        mod = importlib.import_module(f"kitejax.{sub}")
        seen |= {id(getattr(mod, n)) for n in public_names(mod.__name__)}
    return [n for n in public_names("kitejax") if id(getattr(kitejax, n)) not in seen]


def _canonical(obj, fallback: str) -> str:
    mod, qual = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    if (
        isinstance(mod, str)
        and isinstance(qual, str)
        and isinstance(obj, type | types.FunctionType)
    ):
        return f"{mod}.{qual}"
    return fallback


def api_entries(module_name: str) -> str:
    """mkdocstrings entries for the public names of a (sub)package."""
    import kitejax

    names = _top_level_only() if module_name == "kitejax" else public_names(module_name)
    module = importlib.import_module(module_name)
    out = []
    for n in names:
        obj = getattr(module, n)
        target = _canonical(obj, f"{module_name}.{n}")
        aliases = [f"{module_name}.{n}"]
        if getattr(kitejax, n, None) is obj:
            aliases.append(f"kitejax.{n}")
        anchors = "".join(f"[](){{#{a}}}" for a in dict.fromkeys(aliases) if a != target)
        out.append((anchors + "\n" if anchors else "") + f"::: {target}")
    return "\n\n".join(out)


def on_page_markdown(markdown, page, config, files):  # noqa: ARG001 (mkdocs hook)
    if MARKER in markdown:
        markdown = markdown.replace(MARKER, cli_reference())
    return API_RE.sub(lambda m: api_entries(m.group(1)), markdown)
