"""Sphinx configuration of the docs site: the Markdown pages of docs/ (MyST) and the API reference built from
the package's docstrings (autodoc, one page per module). .ci/run builds it with -n -W, so that a link to a missing
page or anchor, or a cross-reference to an object that does not exist, fails (docs/architecture.md, the docs site).
"""

from __future__ import annotations

import builtins
import importlib
import inspect
import pkgutil
import re
import sys
from pathlib import Path
from typing import Any, TypeVar

import zenoh

project = "nldamp"
author = "the nldamp engineers"
extensions = ["myst_parser", "sphinx.ext.autodoc"]
source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build"]
html_theme = "furo"
html_title = "nldamp"

# Markdown: headings get GitHub's anchors (so `page.md#a-heading` links work on GitHub and here, and a
# missing one is a warning); $…$ is not math (the pages use Unicode symbols).
myst_heading_anchors = 4
myst_enable_extensions = ["colon_fence"]

# The API: one page per module of the package, written into docs/_api/ at each build by walking the package
# (_write_api_pages), so a module that is added, moved or split needs no edit here. Private members are
# documented too: docstrings cite them (:func:`_kalman_step`).
autodoc_default_options = {"members": True, "undoc-members": True, "private-members": True,
                           "ignore-module-all": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True

# Strict cross-references to the package's own objects. Other libraries are not built here (no inventory can be
# fetched on a machine without network), so a reference to them — in a signature, mostly — is not checked.
nitpicky = True
_EXTERNAL = sorted(set(sys.stdlib_module_names) | set(dir(builtins)) | {
    "np", "numpy", "NDArray", "ArrayLike", "scipy", "numba", "filterpy", "can", "canopen", "zenoh", "tqdm",
    "matplotlib", "pinocchio", "pin", "mcap", "rich", "pytest", "hypothesis", "Self"}
    | set(dir(zenoh)))  # zenoh's compiled types render without their module (zenoh.Sample → "Sample")
nitpick_ignore_regex = [(r"py:.*", rf"'?~?({'|'.join(map(re.escape, _EXTERNAL))})([.\[].*)?")]
# The docstrings are plain text read in a terminal as much as here: a |x| is a magnitude, not an RST
# substitution, and a "- item" list may follow its introducing line without a blank line. Both are rewritten
# for the renderer; the docstrings stay as they are. (Needed by nldamp/control/{damping,metrics,stability}.py,
# ft/frames.py, runtime/{loop,safety}.py, sim/{batch,scenario}.py.)
_LITERAL = re.compile(r"(``.*?``|`[^`]*`)")


def _plain_bars(line: str) -> str:
    parts = _LITERAL.split(line)
    return "".join(p if i % 2 else p.replace("|", r"\|") for i, p in enumerate(parts))


def _docstring_as_rst(app: Any, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    out: list[str] = []
    for line in lines:
        starts_list = line.lstrip().startswith("- ")
        if starts_list and out and out[-1].strip() and not out[-1].lstrip().startswith("- ") \
                and len(out[-1]) - len(out[-1].lstrip()) == len(line) - len(line.lstrip()):
            out.append("")
        out.append(_plain_bars(line))
    lines[:] = out


def _defined_at(target: str) -> Any:
    """The object a dotted name of the package reaches by imports and attributes, or None."""
    parts = target.lstrip("~").split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj: Any = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        try:
            for attr in parts[cut:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return None
        return obj
    return None


def _assigned_in(cls: type, name: str) -> bool:
    """Whether some method of ``cls`` (or a base) sets ``self.<name>``: an instance attribute."""
    for klass in inspect.getmro(cls):
        try:
            source = inspect.getsource(klass)
        except (OSError, TypeError):
            continue
        if re.search(rf"\bself\.{re.escape(name)}\s*(:[^=]*)?=(?!=)", source):
            return True
    return False


def _resolve(app: Any, env: Any, node: Any, contnode: Any) -> Any:
    """A Python cross-reference that Sphinx did not find, looked up as Python would see it:

    - a name a package re-exports (``nldamp.control.ForceController``), or a method a class inherits
      (``CanRobot.read``), links to where it is defined;
    - a bare name is looked up in the namespace of the module whose docstring uses it (``FrameError`` in a
      module that imports it); if it is another library's, it is shown unlinked, as other libraries are;
    - an instance attribute (``self.rejections = ...``) links to its class.

    Anything else stays missing, and the strict build fails on it.
    """
    if node.get("refdomain") != "py":
        return None
    target = node["reftarget"].lstrip("~")
    here = [node.get("py:module"), node.get("py:class")]
    scopes = [target]
    if here[0]:
        scopes.append(f"{here[0]}.{target}")
        if here[1]:
            scopes.append(f"{here[0]}.{here[1]}.{target}")
    for dotted in scopes:
        obj = _defined_at(dotted)
        if obj is None:
            owner, _, attr = dotted.rpartition(".")
            cls = _defined_at(owner) if owner else None
            if node["reftype"] == "attr" and inspect.isclass(cls) and _assigned_in(cls, attr):
                obj, dotted = cls, owner
            else:
                continue
        if isinstance(obj, TypeVar):
            return contnode  # a signature's type variable: nothing to link to
        module = getattr(obj, "__module__", None) if not inspect.ismodule(obj) else obj.__name__
        if not (isinstance(module, str) and module.split(".")[0] == "nldamp"):
            return contnode  # another library's object: not checked here (see nitpick_ignore_regex)
        name = obj.__name__ if inspect.ismodule(obj) else f"{module}.{getattr(obj, '__qualname__', '')}"
        if not inspect.ismodule(obj) and not hasattr(obj, "__qualname__"):
            name = dotted  # a constant: its own dotted name
        domain = env.get_domain("py")
        for kind in (node["reftype"], "obj"):
            found = domain.resolve_xref(env, node["refdoc"], app.builder, kind, name, node, contnode)
            if found is not None:
                return found
    return None


def _only_the_package(app: Any, what: str, name: str, obj: Any, skip: bool, options: Any) -> bool | None:
    """Document what the package defines, not what a module imports from another library."""
    module = getattr(obj, "__module__", None)
    if (inspect.isfunction(obj) or inspect.isclass(obj)) and isinstance(module, str) \
            and module.split(".")[0] != "nldamp":
        return True
    return None


def _write_api_pages(app: Any) -> None:
    """docs/_api/<module>.md for every module of the package, and the list of them (api.md's toctree)."""
    import nldamp

    out = Path(app.srcdir) / "_api"
    out.mkdir(exist_ok=True)
    names = ["nldamp", *sorted(m.name for m in pkgutil.walk_packages(nldamp.__path__, "nldamp."))]
    wanted = set()
    for name in names:
        page = out / f"{name}.md"
        text = f"# {name}\n\n```{{eval-rst}}\n.. automodule:: {name}\n```\n"
        wanted.add(page)
        if not page.exists() or page.read_text() != text:  # unchanged pages keep their time: no rebuild
            page.write_text(text)
    for stale in set(out.glob("*.md")) - wanted:
        stale.unlink()


def setup(app: Any) -> None:
    app.connect("builder-inited", _write_api_pages)
    app.connect("autodoc-process-docstring", _docstring_as_rst)
    app.connect("autodoc-skip-member", _only_the_package)
    app.connect("missing-reference", _resolve)
