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
from llavida_core.errors import PluginError, brief_repr, error_summary, unknown_name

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

    def plugin_of(self, kind: str, name: str) -> str | None:
        """The plugin that registered ``name`` as a ``kind`` (None when none did)."""
        found = self.items.get(kind, {}).get(name)
        return found.plugin if found is not None else None

    def names(self, kind: str) -> list[str]:
        return sorted(self.items.get(kind, {}))

    def all(self) -> list[Registration]:
        return [r for kind in hookspecs.KIND_HOOKS for r in sorted(self.items.get(kind, {}).values(),
                                                                  key=lambda r: r.name)]

    # Short-hands used across the code base.
    def backbone(self, name: str):
        return self.get("backbone", name)

    def perception(self, name: str, options: dict | None = None, source: str | None = None):
        """The perception provider ``name`` reading ``source`` (``NAME:SOURCE``; a provider that takes none:
        one-line UserError) and configured with ``options``, parsed once here by its own options class."""
        provider = self.get("perception", name)
        if source:
            provider = self._plugin_call("perception", name, "with_source", provider.with_source, source)
        settings = provider.parse_options(options)
        return self._plugin_call("perception", name, "configure", provider.configure, settings)

    def reward(self, name: str, options: dict | None = None):
        """The reward ``name`` configured with ``options`` (a ``rewards`` term's), parsed once here by its own
        options class (a bad option: one-line UserError)."""
        reward = self.get("reward", name)
        return self._plugin_call("reward", name, "configure", reward.configure, reward.parse_options(options))

    def _plugin_call(self, kind: str, name: str, method: str, call, *args):
        """``call(*args)``, a method of a registered object: its own UserError as it is; any other exception, or
        a result that is no ``kind``, is one line naming the plugin (a third party's bug, not a traceback)."""
        from llavida_core.errors import UserError

        where = f"{kind} {name!r} (plugin {self.plugin_of(kind, name)!r})"
        try:
            result = call(*args)
        except UserError:
            raise
        except Exception as err:
            raise PluginError(f"{where}: {method}() raised {error_summary(err)}") from err
        base = kind_type(kind)
        if not isinstance(result, base):
            raise PluginError(f"{where}: {method}() returned {brief_repr(result)}; expected a {base.__name__}")
        return result

    def template(self, name: str):
        return self.get("template", name)

    def tiler(self, name: str):
        return self.get("tiler", name)

    def labeler(self, name: str, options: dict | None = None):
        """The labeler ``name`` configured with ``options``, parsed once here by its own options class (a bad
        option, a missing model file: one-line UserError)."""
        labeler = self.get("labeler", name)
        return labeler.configure(labeler.parse_options(options or {}))

    def backbone_options(self, backbone, options: dict | None = None):
        """A backbone's load options (``backbone_options`` of a run config) with the tiler and the chat template
        looked up here by name, so that those registered by any plugin can be chosen (UserError naming what is
        wrong). Parsed again with the objects, so checks that need the tiler (a pixel budget) see every one."""
        parsed = backbone.parse_options(dict(options or {}))
        update = {}
        if isinstance(parsed.tiler, str):
            update["tiler"] = self.tiler(parsed.tiler)
        if isinstance(parsed.template, str):
            update["template"] = self.template(parsed.template)
        return backbone.parse_options({**dict(options or {}), **update}) if update else parsed


def _plugin_version(pm: pluggy.PluginManager, plugin: object) -> str | None:
    for p, dist in pm.list_plugin_distinfo():
        if p is plugin:
            return dist.version
    return getattr(plugin, "__version__", None)


def _skip_hint(plugin: str) -> str:
    return f"; --disable-plugin {plugin} starts without it"


def _invalid(plugin: str, err: pluggy.PluginValidationError) -> PluginError:
    """pluggy's refusal of a hook (a wrong signature, an unknown hook name) as one line."""
    return PluginError(f"plugin {plugin!r}: {' '.join(str(err).split())}{_skip_hint(plugin)}")


def kind_type(kind: str) -> type:
    """The class every object registered as ``kind`` must be an instance of (``hookspecs.KIND_TYPES``)."""
    import importlib

    module, _, name = hookspecs.KIND_TYPES[kind].partition(":")
    return getattr(importlib.import_module(module), name)


def _registrar(registry: Registry, kind: str, hook_name: str, plugin: str, version: str | None):
    """The ``register`` callback handed to one plugin's hook: checks the object, attributes it to ``plugin``."""
    base = kind_type(kind)

    def register(obj):
        where = f"plugin {plugin!r} ({hook_name})"
        if not isinstance(obj, base):
            raise PluginError(f"{where} registered {brief_repr(obj)} as a {kind}; expected an instance of "
                              f"{base.__module__}.{base.__qualname__}{_skip_hint(plugin)}")
        name = getattr(obj, "name", None)
        if not isinstance(name, str) or not name:
            raise PluginError(f"{where} registered a {kind} without a string `name`: {brief_repr(obj)}")
        bucket = registry.items.setdefault(kind, {})
        if name in bucket:
            raise PluginError(f"{kind} {name!r} is registered twice: by plugin {bucket[name].plugin!r} "
                              f"and by plugin {plugin!r}")
        bucket[name] = Registration(kind, name, obj, plugin, version)

    return register


def _collect(pm: pluggy.PluginManager) -> Registry:
    registry = Registry(pm)
    plugins = sorted(((pm.get_name(p), p) for p in pm.get_plugins()), key=lambda item: item[0])
    for kind, hook_name in hookspecs.KIND_HOOKS.items():
        implemented = {id(impl.plugin) for impl in getattr(pm.hook, hook_name).get_hookimpls()}
        for plugin_name, plugin in plugins:
            if id(plugin) not in implemented:
                if hasattr(plugin, hook_name):  # a plain function of the hook's name: silently never called
                    raise PluginError(f"plugin {plugin_name!r} defines {hook_name} without @hookimpl (from "
                                      f"llavida_core.hookspecs){_skip_hint(plugin_name)}")
                continue
            register = _registrar(registry, kind, hook_name, plugin_name, _plugin_version(pm, plugin))
            # One plugin at a time (through pluggy, so tracing sees it) to attribute each registration.
            others = [p for n, p in plugins if n != plugin_name]
            try:
                pm.subset_hook_caller(hook_name, remove_plugins=others)(register=register)
            except PluginError:
                raise
            except Exception as err:  # a plugin's bug: one line naming it and the hook, not a traceback
                raise PluginError(f"plugin {plugin_name!r}: hook {hook_name} raised {error_summary(err)}"
                                  f"{_skip_hint(plugin_name)}") from err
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
    """Build a fresh plugin manager. Never module-global: tests and the CLI each make their own.

    A name in ``disabled`` or ``LLAVIDA_LOAD_PLUGINS`` that is no plugin is refused (a typo used to leave the
    plugin on, or off, silently); a disabled plugin is never imported, so one that fails at import can be
    switched off."""
    pm = pluggy.PluginManager("llavida")
    pm.add_hookspecs(hookspecs)
    extra_plugins = list(extra_plugins)
    modules = _env_module_names()
    entry_points = _entry_point_names()
    disabled = set(disabled)
    known = {*entry_points, *modules, *(name for _, name in extra_plugins)}
    unknown = sorted(disabled - known)
    if unknown:
        raise PluginError(f"--disable-plugin {unknown[0]!r}: no plugin of that name; known: "
                          f"{', '.join(sorted(known))}")
    for name in disabled:
        pm.set_blocked(name)
    if trace is None:
        trace = os.environ.get(TRACE_ENV, "") not in ("", "0")
    if trace:
        pm.trace.root.setwriter(lambda msg: sys.stderr.write(msg))
        pm.enable_tracing()
    if load_entry_points:
        _load_entry_points(pm, entry_points)
    for plugin, name in [*extra_plugins, *_env_modules(pm, modules)]:
        if not pm.is_blocked(name):
            _register(pm, plugin, name)
    try:
        pm.check_pending()  # a @hookimpl whose name is no hook (a typo) would never be called
    except pluggy.PluginValidationError as err:
        raise _invalid(pm.get_name(err.plugin) or brief_repr(err.plugin), err) from None
    return pm


def _entry_point_names() -> list[str]:
    import importlib.metadata

    return sorted({ep.name for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)})


def _load_entry_points(pm: pluggy.PluginManager, names: list[str]) -> None:
    """The installed plugins (those of ``LLAVIDA_LOAD_PLUGINS`` when it is set), one at a time so that a
    failing one is named."""
    allow = _allowlist()
    if allow is not None:
        unknown = sorted(allow - set(names))
        if unknown:
            raise PluginError(f"{ALLOWLIST_ENV}: no installed plugin {unknown[0]!r}; installed: "
                              f"{', '.join(names) if names else '(none)'}")
        names = [n for n in names if n in allow]
    for name in names:
        if pm.is_blocked(name):
            continue  # never imported
        try:
            pm.load_setuptools_entrypoints(ENTRY_POINT_GROUP, name=name)
        except pluggy.PluginValidationError as err:
            raise _invalid(name, err) from None
        except Exception as err:  # an import error of a third-party plugin: one line, not a traceback
            raise PluginError(f"plugin {name!r} cannot be loaded ({error_summary(err)}){_skip_hint(name)}") from err


def _register(pm: pluggy.PluginManager, plugin: object, name: str) -> None:
    """``pm.register`` with its refusals as one line: a wrong hook signature, a module registered twice."""
    try:
        pm.register(plugin, name=name)
    except pluggy.PluginValidationError as err:
        raise _invalid(name, err) from None
    except ValueError:
        other = next((pm.get_name(p) for p in pm.get_plugins() if p is plugin), None)
        if other is not None:  # e.g. LLAVIDA_PLUGIN_MODULES naming the module of an installed entry point
            raise PluginError(f"plugin {name!r}: this module is already loaded as plugin {other!r}; name it "
                              f"once") from None
        raise PluginError(f"plugin {name!r}: another plugin is already registered under this name") from None


def _env_module_names() -> list[str]:
    return [n for n in (n.strip() for n in os.environ.get(MODULES_ENV, "").split(",")) if n]


def _env_modules(pm: pluggy.PluginManager, names: list[str]) -> list[tuple[object, str]]:
    """The modules named in ``LLAVIDA_PLUGIN_MODULES``, imported unless disabled (a failing import: one line)."""
    import importlib

    out = []
    for name in names:
        if pm.is_blocked(name):
            continue  # never imported: --disable-plugin switches off a module that fails at import
        try:
            out.append((importlib.import_module(name), name))
        except Exception as err:  # any import failure of an operator's module is one line, not a traceback
            raise PluginError(f"{MODULES_ENV}: cannot import plugin module {name!r} ({error_summary(err)})"
                              f"{_skip_hint(name)}") from None
    return out


def load_registry(**kwargs) -> Registry:
    """Plugin manager + everything its plugins registered."""
    return registry_of(make_plugin_manager(**kwargs))


def plugin_environment() -> tuple:
    """The environment a plugin manager is built from (a manager built under another one is not reused)."""
    return tuple(os.environ.get(name) for name in (ALLOWLIST_ENV, MODULES_ENV, TRACE_ENV))


def registry_of(pm: pluggy.PluginManager) -> Registry:
    """Everything the plugins of ``pm`` registered (the CLI's: the manager its commands came from)."""
    return _collect(pm)


CORE_PLUGIN = "core"
COMMANDS_HOOK = "register_commands"


def add_commands(pm: pluggy.PluginManager, cli: Any, command_names) -> None:
    """Each plugin's ``register_commands(cli)``, one at a time: the core plugin first (the built-in commands,
    added even where the switches leave core out, since they are the CLI itself), then the others by name.

    A hook that raises, or a command name taken already, is one line naming the plugin. ``command_names(cli)``
    lists the names ``cli`` holds so far (the CLI's reader: this module knows no typer)."""
    plugins = sorted(((pm.get_name(p), p) for p in pm.get_plugins()), key=lambda i: (i[0] != CORE_PLUGIN, i[0]))
    implemented = {id(impl.plugin) for impl in getattr(pm.hook, COMMANDS_HOOK).get_hookimpls()}
    calls = [] if any(name == CORE_PLUGIN for name, _ in plugins) else [(CORE_PLUGIN, _core_commands)]
    for name, plugin in plugins:
        if id(plugin) in implemented:  # through pluggy, so tracing sees it
            others = [p for n, p in plugins if n != name]
            calls.append((name, pm.subset_hook_caller(COMMANDS_HOOK, remove_plugins=others)))
        elif hasattr(plugin, COMMANDS_HOOK):
            raise PluginError(f"plugin {name!r} defines {COMMANDS_HOOK} without @hookimpl (from "
                              f"llavida_core.hookspecs){_skip_hint(name)}")
    owners: dict[str, str] = {}
    for name, call in calls:
        try:
            call(cli=cli)
        except PluginError:
            raise
        except Exception as err:  # a plugin's bug: one line naming it, not a traceback
            raise PluginError(f"plugin {name!r}: hook {COMMANDS_HOOK} raised {error_summary(err)}"
                              f"{_skip_hint(name)}") from err
        names = list(command_names(cli))
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise PluginError(f"command {twice[0]!r} is registered twice: by plugin "
                              f"{owners.get(twice[0], name)!r} and by plugin {name!r}{_skip_hint(name)}")
        owners.update({n: name for n in names if n not in owners})


def _core_commands(cli: Any) -> None:
    """The core plugin's commands where the switches leave core out (its module imported for them alone)."""
    import importlib.metadata

    found = list(importlib.metadata.entry_points(group=ENTRY_POINT_GROUP, name=CORE_PLUGIN))
    if not found:
        raise PluginError(f"the core plugin (entry point {CORE_PLUGIN!r} of group {ENTRY_POINT_GROUP!r}) is not "
                          f"installed; install llavida (pip install -e .)")
    getattr(found[0].load(), COMMANDS_HOOK)(cli=cli)
