"""Resolve the docstrings' cross-references that Sphinx's Python domain cannot, and only those.

Two kinds of reference miss in newton_vbd's docstrings, though their target exists:

* a public object is documented under its public name (``newton_vbd.VBDConfig``) while the
  docstrings around it name it from its own module (``newton_vbd.config.VBDConfig``, or just
  ``RigidConfig`` next to it in ``config.py``);
* the target is an internal object whose module is documented by its docstring only (a Warp
  kernel, ``wp.func`` or ``wp.struct``, a private helper, an instance attribute): the reference
  links to that module (or to its package, where the module has no entry of its own).

A reference whose target does not exist at all (a renamed or removed function) is left
unresolved, so the nitpicky build (``-n -W``) fails on it as it should.
"""

from __future__ import annotations

import importlib
import inspect
import re

from sphinx.util.nodes import make_refnode

PUBLIC = "newton_vbd"


def public_aliases() -> dict[str, str]:
    """Real name → documented public name of what ``newton_vbd`` exports (config.VBDConfig → VBDConfig)."""
    package = importlib.import_module(PUBLIC)
    aliases = {}
    for name in package.__all__:
        obj = getattr(package, name, None)  # None: __all__ names what is not there (autodoc says so)
        module = getattr(obj, "__module__", None)
        if module and module != PUBLIC:
            aliases[f"{module}.{name}"] = f"{PUBLIC}.{name}"
    return aliases


def lookup(dotted: str):
    """The object ``dotted`` names and the module it lives in, or None when it does not exist."""
    if not dotted.startswith(PUBLIC + "."):
        return None
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        module_name = ".".join(parts[:cut])
        try:
            obj = importlib.import_module(module_name)
        except ImportError:
            continue
        module = obj
        for attr in parts[cut:]:
            if not hasattr(obj, attr):
                if not (isinstance(obj, type) and instance_attribute(obj, attr)):
                    return None
                obj = None
            else:
                obj = getattr(obj, attr)
        return obj, module
    return None


def instance_attribute(cls: type, attr: str) -> bool:
    """Whether ``cls`` (or a base) assigns ``self.<attr>`` in its source: an attribute of its instances."""
    pattern = re.compile(rf"\bself\.{re.escape(attr)}\s*(:[^=]+)?=[^=]")
    for base in cls.__mro__:
        try:
            source = inspect.getsource(base)
        except (OSError, TypeError):
            continue
        if pattern.search(source):
            return True
    return False


def candidates(target: str, module: str | None, cls: str | None, aliases: dict[str, str]) -> list[str]:
    """Full names ``target`` may mean where it is written, nearest first."""
    names = []
    contexts = []
    if module and cls:
        contexts.append(f"{module}.{cls}")
    if module:
        contexts.append(module)
        if "." in module:
            contexts.append(module.rsplit(".", 1)[0])  # a sibling module's name, as ":mod:`.solve`" means it
    # Written next to a public object in its own module: config.py's RigidConfig beside VBDConfig.
    for context in list(contexts):
        for real, public in aliases.items():
            if context == public or context.startswith(public + "."):
                real_module = real.rsplit(".", 1)[0]
                contexts.append(real_module)
    if module == PUBLIC and not cls:
        contexts.extend(sorted({real.rsplit(".", 1)[0] for real in aliases}))
    for context in contexts:
        names.append(f"{context}.{target}")
    names.append(target)
    names.append(f"{PUBLIC}.{target}")
    return names


def resolve(app, env, node, contnode):
    if node.get("refdomain") != "py":
        return None
    domain = env.get_domain("py")
    target = node["reftarget"].lstrip(".~")
    aliases = env.app.config._package_aliases
    types = set(domain.objtypes_for_role(node["reftype"]) or ())
    for name in candidates(target, node.get("py:module"), node.get("py:class"), aliases):
        obj = domain.objects.get(name)
        if obj is not None and obj.objtype in types:
            return make_refnode(app.builder, node["refdoc"], obj.docname, obj.node_id, contnode, name)
        # A public object documented under its public name.
        for real, public in aliases.items():
            if name == real or name.startswith(real + "."):
                documented = public + name[len(real) :]
                obj = domain.objects.get(documented)
                if obj is not None and obj.objtype in types:
                    return make_refnode(app.builder, node["refdoc"], obj.docname, obj.node_id, contnode, documented)
        # An internal object that exists: link to its documented module.
        found = lookup(name)
        if found is None:
            continue
        _, module = found
        module_name = module.__name__
        while module_name not in domain.modules and "." in module_name:
            module_name = module_name.rsplit(".", 1)[0]  # a module documented within its package's page
        entry = domain.modules.get(module_name)
        if entry is not None:
            return make_refnode(app.builder, node["refdoc"], entry.docname, entry.node_id, contnode, name)
    return None


def remember_aliases(app, config):
    config._package_aliases = public_aliases()


def setup(app):
    app.connect("config-inited", remember_aliases)
    app.connect("missing-reference", resolve)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
