"""The plugin manager factory and the registry of what plugins registered.

Built-in plugins are ordinary entry points in the ``llavida`` group. Operator switches:
``LLAVIDA_LOAD_PLUGINS`` (comma-separated allowlist of entry-point names; empty = none),
``LLAVIDA_PLUGIN_MODULES`` (comma-separated importable modules registered as plugins, each under its module
name: a local plugin without packaging it),
``disabled`` (the CLI's ``--disable-plugin NAME``) and ``trace`` (``--trace-plugins`` or
``LLAVIDA_TRACE_PLUGINS=1``: every hook call is written to stderr).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import pluggy

from llavida_core import hookspecs
from llavida_core.errors import PluginError, unknown_name

ENTRY_POINT_GROUP = "llavida"
ALLOWLIST_ENV = "LLAVIDA_LOAD_PLUGINS"
MODULES_ENV = "LLAVIDA_PLUGIN_MODULES"
TRACE_ENV = "LLAVIDA_TRACE_PLUGINS"


@dataclass(frozen=True)
class Registration:
    kind: str
    name: str
    obj: Any
    plugin: str
    version: str | None


@dataclass
class Registry:
    """Everything the loaded plugins registered, by kind and name."""

    pm: pluggy.PluginManager
    items: dict[str, dict[str, Registration]] = field(default_factory=dict)

    def get(self, kind: str, name: str) -> Any:
        found = self.items.get(kind, {})
        if name not in found:
            raise unknown_name(kind, name, found)
        return found[name].obj

    def names(self, kind: str) -> list[str]:
        return sorted(self.items.get(kind, {}))

    def all(self) -> list[Registration]:
        return [r for kind in hookspecs.KIND_HOOKS for r in sorted(self.items.get(kind, {}).values(),
                                                                  key=lambda r: r.name)]

    # Short-hands used across the code base.
    def backbone(self, name: str):
        return self.get("backbone", name)

    def perception(self, name: str):
        return self.get("perception", name)

    def reward(self, name: str):
        return self.get("reward", name)

    def template(self, name: str):
        return self.get("template", name)

    def tiler(self, name: str):
        return self.get("tiler", name)

    def backbone_options(self, backbone, options: dict | None = None):
        """A backbone's load options (``backbone_options`` of a run config) with the tiler and the chat template
        looked up here by name, so that those registered by any plugin can be chosen (UserError naming what is
        wrong)."""
        parsed = backbone.parse_options(dict(options or {}))
        update = {}
        if isinstance(parsed.tiler, str):
            update["tiler"] = self.tiler(parsed.tiler)
        if isinstance(parsed.template, str):
            update["template"] = self.template(parsed.template)
        return parsed.model_copy(update=update) if update else parsed


def _plugin_version(pm: pluggy.PluginManager, plugin: object) -> str | None:
    for p, dist in pm.list_plugin_distinfo():
        if p is plugin:
            return dist.version
    return getattr(plugin, "__version__", None)


def _collect(pm: pluggy.PluginManager) -> Registry:
    registry = Registry(pm)
    plugins = [(pm.get_name(p), p) for p in pm.get_plugins()]
    for kind, hook_name in hookspecs.KIND_HOOKS.items():
        for plugin_name, plugin in sorted(plugins, key=lambda item: item[0]):
            if not hasattr(plugin, hook_name):
                continue
            version = _plugin_version(pm, plugin)

            def register(obj, _kind=kind, _plugin=plugin_name, _version=version):
                name = getattr(obj, "name", None)
                if not isinstance(name, str) or not name:
                    raise PluginError(f"plugin {_plugin!r} registered a {_kind} without a string `name`: {obj!r}")
                bucket = registry.items.setdefault(_kind, {})
                if name in bucket:
                    raise PluginError(
                        f"{_kind} {name!r} is registered twice: by plugin {bucket[name].plugin!r} "
                        f"and by plugin {_plugin!r}"
                    )
                bucket[name] = Registration(_kind, name, obj, _plugin, _version)

            # One plugin at a time (through pluggy, so tracing sees it) to attribute each registration.
            others = [p for n, p in plugins if n != plugin_name]
            pm.subset_hook_caller(hook_name, remove_plugins=others)(register=register)
    return registry


def _allowlist() -> set[str] | None:
    raw = os.environ.get(ALLOWLIST_ENV)
    if raw is None:
        return None
    return {p.strip() for p in raw.split(",") if p.strip()}


def make_plugin_manager(
    *,
    disabled: Iterable[str] = (),
    extra_plugins: Iterable[tuple[object, str]] = (),
    load_entry_points: bool = True,
    trace: bool | None = None,
) -> pluggy.PluginManager:
    """Build a fresh plugin manager. Never module-global: tests and the CLI each make their own."""
    pm = pluggy.PluginManager("llavida")
    pm.add_hookspecs(hookspecs)
    disabled = set(disabled)
    for name in disabled:
        pm.set_blocked(name)
    if trace is None:
        trace = os.environ.get(TRACE_ENV, "") not in ("", "0")
    if trace:
        pm.trace.root.setwriter(lambda msg: sys.stderr.write(msg))
        pm.enable_tracing()
    if load_entry_points:
        allow = _allowlist()
        if allow is None:
            pm.load_setuptools_entrypoints(ENTRY_POINT_GROUP)
        else:
            for name in sorted(allow):
                pm.load_setuptools_entrypoints(ENTRY_POINT_GROUP, name=name)
    for plugin, name in [*extra_plugins, *_env_modules()]:
        if not pm.is_blocked(name):
            pm.register(plugin, name=name)
    return pm


def _env_modules() -> list[tuple[object, str]]:
    """The modules named in ``LLAVIDA_PLUGIN_MODULES``, imported (a failing import: one line)."""
    import importlib

    out = []
    for name in (n.strip() for n in os.environ.get(MODULES_ENV, "").split(",")):
        if not name:
            continue
        try:
            out.append((importlib.import_module(name), name))
        except Exception as err:  # any import failure of an operator's module is one line, not a traceback
            raise PluginError(f"{MODULES_ENV}: cannot import plugin module {name!r} ({type(err).__name__}: "
                              f"{str(err).splitlines()[0] if str(err) else ''})") from None
    return out


def load_registry(**kwargs) -> Registry:
    """Plugin manager + everything its plugins registered."""
    return _collect(make_plugin_manager(**kwargs))
