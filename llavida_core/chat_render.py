"""Chat templates rendered in a jinja2 sandbox with a work budget.

A checkpoint's chat template is code from elsewhere. jinja2's sandbox stops it from reaching python
internals, but not from running for hours: ``range`` is capped per call only, so nested loops multiply, and
``'x' * 10**12`` or a macro calling itself twice per level run unbounded. Here every render has a budget:

- at most :data:`MAX_OPERATIONS` operations in total: loop iterations, calls (macros, methods, recursive loops),
  filters, attribute and item lookups, intercepted operators and output pieces;
- no value and no output over :data:`MAX_CHARS` characters, checked *before* an operator or a call builds it
  (``'x' * n``, ``s.ljust(n)``, ``'%999999999s' % ''``), and on what a filter or call returned;
- templates over :data:`MAX_TEMPLATE_CHARS` characters are refused, and a recursion that overflows python's
  stack is an error like the others.

The environment is the one transformers renders chat templates with (``ImmutableSandboxedEnvironment`` with
``trim_blocks`` / ``lstrip_blocks``, ``loopcontrols``, the ``{% generation %}`` tag, ``tojson`` without HTML
escaping, ``raise_exception``, ``strftime_now``, ``dict``, ``namespace``) and the variables are the ones
``processor.apply_chat_template(..., tokenize=False)`` passes (``messages``, ``tools``, ``documents``,
``add_generation_prompt`` and the tokenizer's special tokens), so a real template renders the same bytes
(``tests/test_guard_weights.py`` checks the three backbones' against ``apply_chat_template``).
"""

from __future__ import annotations

import functools
import json
import re
from contextvars import ContextVar
from typing import Any

import jinja2
from jinja2 import nodes
from jinja2.ext import Extension
from jinja2.runtime import LoopContext
from jinja2.sandbox import ImmutableSandboxedEnvironment

from llavida_core.errors import UserError

MAX_OPERATIONS = 100_000  # the three real templates spend 40-60 on a six-view prompt; ~2 s of macro calls
MAX_CHARS = 4 * 2**20  # of any value a template builds, and of its output (real prompts: a few thousand)
MAX_TEMPLATE_CHARS = 256 * 2**10
_LONG_NUMBER = re.compile(r"\d{7,}")  # a width or precision of a million or more in a format string
_COUNT = "_llavida_count"  # the filter every for loop's iterable is wrapped in

_budget: ContextVar[list | None] = ContextVar("llavida_template_budget", default=None)


class TemplateBudgetError(jinja2.exceptions.SecurityError):
    """The template did more work, or built a bigger value, than one render may."""


def _tick() -> None:
    left = _budget.get()
    if left is None:  # outside a render (jinja folds constants at compile time): only the size checks apply
        return
    left[0] -= 1
    if left[0] < 0:
        raise TemplateBudgetError(f"the template did more than {MAX_OPERATIONS:,} operations")


def _size(value: Any) -> int:
    return len(value) if isinstance(value, (str, bytes, list, tuple, dict)) else 0


def _check_size(value: Any) -> Any:
    if _size(value) > MAX_CHARS:
        raise TemplateBudgetError(f"the template built a value of over {MAX_CHARS:,} items")
    return value


_PADDING = frozenset({"ljust", "rjust", "center", "zfill", "expandtabs", "indent", "wordwrap"})
_FORMATS = frozenset({"%", "format", "format_map"})
_NESTED_FIELD = re.compile(r"\{[^{}]*\{")  # '{:>{w}}': a width from the arguments


def _check_call(name: str, values) -> None:
    """Refuse a call that could build a value over MAX_CHARS before it runs: the product of its two largest
    sizes bounds what it makes (``s.replace('', t)``, ``sep.join(xs)``; integers count as sizes where they are
    widths: ``s.ljust(n)``, ``s|indent(n)``, ``'%*s' % (n, '')``); a format string may not hold a width over
    MAX_CHARS (``'%999999999s'``)."""
    values = list(values)
    fmt = next((v for v in values if isinstance(v, str)), None) if name in _FORMATS else None
    if fmt is not None and _LONG_NUMBER.search(fmt):
        raise TemplateBudgetError("a format width or precision of the template is too large")
    widths = name in _PADDING or (fmt is not None and ("*" in fmt or _NESTED_FIELD.search(fmt) is not None))
    sizes = sorted(abs(v) if widths and isinstance(v, int) and not isinstance(v, bool) else _size(v)
                   for v in values)
    if len(sizes) >= 2 and (sizes[-1] + 1) * (sizes[-2] + 1) > 4 * MAX_CHARS:
        raise TemplateBudgetError(f"a call of the template could build a value of over {MAX_CHARS:,} items")


class _Counted:
    """A loop's iterable that spends one operation per item (and keeps ``len`` for ``loop.length``)."""

    def __init__(self, iterable):
        self._iterable = iterable

    def __len__(self) -> int:
        return len(self._iterable)

    def __iter__(self):
        for item in self._iterable:
            _tick()
            yield item


class _Generation(Extension):
    """transformers' ``{% generation %}`` tag: renders its body (the assistant-mask tracking is unused here)."""

    tags = {"generation"}

    def parse(self, parser):
        lineno = next(parser.stream).lineno
        body = parser.parse_statements(["name:endgeneration"], drop_needle=True)
        return nodes.CallBlock(self.call_method("_body"), [], [], body).set_lineno(lineno)

    def _body(self, caller):
        return caller()


class _Namespace(jinja2.utils.Namespace):
    # As transformers': no underscore-prefixed attributes (no way to reach python internals through one).
    def __init__(*args, **kwargs):
        self, args = args[0], args[1:]
        attrs = dict(*args, **kwargs)
        for name in attrs:
            _Namespace._check_name(name)
        jinja2.utils.Namespace.__init__(self, attrs)

    def __setitem__(self, name, value):
        _Namespace._check_name(name)
        jinja2.utils.Namespace.__setitem__(self, name, value)

    @staticmethod
    def _check_name(name):
        if isinstance(name, str) and name.startswith("_"):
            raise jinja2.exceptions.SecurityError(f"chat templates cannot store the attribute {name!r}")


class _TemplateDict:
    def __call__(self, *args, **kwargs):
        return dict(*args, **kwargs)

    def fromkeys(self, *args, **kwargs):
        return dict.fromkeys(*args, **kwargs)


def _raise_exception(message):
    raise jinja2.exceptions.TemplateError(message)


def _tojson(x, ensure_ascii=False, indent=None, separators=None, sort_keys=False):
    return json.dumps(x, ensure_ascii=ensure_ascii, indent=indent, separators=separators, sort_keys=sort_keys)


def _strftime_now(fmt):
    from datetime import datetime

    return datetime.now().strftime(fmt)


def _budgeted(name: str, fn):
    @functools.wraps(fn)  # copies jinja's pass_context / pass_eval_context marks too
    def filtered(*args, **kwargs):
        _tick()
        _check_call(name, (*args, *kwargs.values()))
        return _check_size(fn(*args, **kwargs))

    return filtered


class BudgetedEnvironment(ImmutableSandboxedEnvironment):
    """transformers' chat-template environment, every operation counted against the render's budget."""

    intercepted_binops = frozenset({"*", "**", "%", "+"})

    def __init__(self):
        super().__init__(trim_blocks=True, lstrip_blocks=True, extensions=[_Generation, "jinja2.ext.loopcontrols"])
        self.filters["tojson"] = _tojson
        self.filters = {name: _budgeted(name, fn) for name, fn in self.filters.items()}
        self.filters[_COUNT] = _Counted
        self.globals.update(raise_exception=_raise_exception, strftime_now=_strftime_now, dict=_TemplateDict(),
                            namespace=_Namespace)

    def call_binop(self, context, operator, left, right):
        _tick()
        if operator == "**" and isinstance(left, int) and isinstance(right, int) and right > 0 \
                and abs(left) > 1 and abs(left).bit_length() * right > 8 * MAX_CHARS:
            raise TemplateBudgetError("a power of the template is too large")
        if operator == "*" and (_size(left) or _size(right)):
            n = right if _size(left) else left
            if isinstance(n, int) and (_size(left) or _size(right)) * max(n, 0) > MAX_CHARS:
                raise TemplateBudgetError(f"the template built a value of over {MAX_CHARS:,} items")
        if operator == "%" and isinstance(left, str):
            _check_call("%", (left, *(right if isinstance(right, tuple) else (right,))))
        if operator == "+" and _size(left) + _size(right) > MAX_CHARS:
            raise TemplateBudgetError(f"the template built a value of over {MAX_CHARS:,} items")
        return _check_size(super().call_binop(context, operator, left, right))

    def getattr(self, obj, attribute):
        _tick()
        return super().getattr(obj, attribute)

    def getitem(self, obj, argument):
        _tick()
        return super().getitem(obj, argument)

    def call(__self, __context, __obj, *args, **kwargs):  # noqa: N805 (jinja's signature)
        _tick()
        if isinstance(__obj, LoopContext) and args:  # a recursive loop: count its items too
            args = (_Counted(args[0]), *args[1:])
        target = getattr(__obj, "__wrapped__", __obj)  # str.format comes wrapped by the sandbox
        bound = getattr(target, "__self__", None)
        values = [v for k, v in kwargs.items() if k != "_loop_vars"]
        _check_call(getattr(target, "__name__", ""),
                    (bound, *args, *values) if isinstance(bound, (str, list, tuple, dict)) else (*args, *values))
        return _check_size(super().call(__context, __obj, *args, **kwargs))


class _CountLoops(jinja2.visitor.NodeTransformer):
    def visit_For(self, node):
        self.generic_visit(node)
        node.iter = nodes.Filter(node.iter, _COUNT, [], [], None, None, lineno=node.lineno)
        return node


@functools.lru_cache(maxsize=16)
def compile_template(source: str):
    """``source`` compiled in the budgeted environment (cached: one compile per template text)."""
    if len(source) > MAX_TEMPLATE_CHARS:
        raise TemplateBudgetError(f"the template is over {MAX_TEMPLATE_CHARS:,} characters")
    env = BudgetedEnvironment()
    tree = _CountLoops().visit(env.parse(source))
    return env.from_string(tree)


def render(source: str, **variables) -> str:
    """Render ``source`` with ``variables`` within the budget (jinja2 errors and budget errors propagate)."""
    template = compile_template(source)
    token = _budget.set([MAX_OPERATIONS])
    try:
        out, chars = [], 0
        for piece in template.generate(**variables):
            _tick()
            chars += len(piece)
            if chars > MAX_CHARS:
                raise TemplateBudgetError(f"the template wrote over {MAX_CHARS:,} characters")
            out.append(piece)
        return "".join(out)
    finally:
        _budget.reset(token)


def template_error(err: BaseException) -> str:
    """One line for a template that failed to compile or render."""
    if isinstance(err, RecursionError):
        return "it recursed too deeply"
    lines = str(err).strip().splitlines() or [type(err).__name__]
    where = f" (line {err.lineno})" if isinstance(err, jinja2.TemplateSyntaxError) and err.lineno else ""
    return f"{type(err).__name__}{where}: {lines[0]}"


def processor_template(processor) -> str:
    """The template ``apply_chat_template`` would use (a dict of named templates: its ``default``)."""
    template = getattr(processor, "chat_template", None)
    if template is None:
        template = getattr(getattr(processor, "tokenizer", None), "chat_template", None)
    if isinstance(template, dict):
        template = template.get("default")
    if not isinstance(template, str):
        raise UserError("the processor has no chat template (or none named 'default')")
    return template


def render_messages(processor, messages: list[dict], *, add_generation_prompt: bool) -> str:
    """``processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=...)`` within the budget;
    a failing or over-budget template is a UserError (one line)."""
    tokenizer = getattr(processor, "tokenizer", processor)
    specials = {k: v for k, v in dict(getattr(tokenizer, "special_tokens_map", {}) or {}).items()
                if isinstance(v, (str, list))}
    try:
        return render(processor_template(processor), messages=messages, tools=None, documents=None,
                      add_generation_prompt=add_generation_prompt, **specials)
    except UserError:
        raise
    except Exception as err:  # the template is input: whatever it raises (RecursionError too) is one line
        raise UserError(f"chat template: {template_error(err)}") from None


def check_processor_template(processor, where: str) -> None:
    """The processor's chat template renders a one-message conversation within the budget (UserError naming
    ``where``): a template that fails or runs away on the smallest input is refused at load, not mid-stage."""
    try:
        render_messages(processor, [{"role": "user", "content": [{"type": "text", "text": "x"}]}],
                        add_generation_prompt=True)
    except UserError as err:
        raise UserError(f"{where}: {err}") from None
