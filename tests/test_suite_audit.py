"""The suite audits itself: no test that asserts nothing, no check that cannot fail.

Every `test_*` function (or method of a `Test*` class) in tests/*.py is parsed with `ast`
(nothing is imported, no JAX) and must reach at least one *check*:

- an `assert` statement;
- a call of `pytest.raises`, `pytest.warns` or `pytest.fail` (a skip is not a check);
- a call of a NumPy testing function (`np.testing.assert_*`, `numpy.testing.*`, or a name
  imported from `numpy.testing`), or of `jax.test_util.check_grads`;
- a call of a function whose own body reaches a check, resolved by name, transitively: a
  function of the same module (nested ones included), or one imported by name from another
  test module (`from test_fit import assert_recovered`), or reached as `module.function`
  through `import test_gradients as tg`. A call named `assert_*` / `check_*` / `expect_*`
  counts only when it resolves to such a function: its name alone proves nothing.

A check that is trivially true is flagged wherever it is:

- `assert` of a constant that is true (`assert True`, `assert 1`, `assert "msg"`), or of a
  tuple (`assert (x, "msg")`, always true: the message was meant to follow a comma);
- a reflexive comparison, both sides the same expression (`x == x`, `x <= x`, `x is x`,
  and any `assert_*(x, x, ...)` call such as `np.testing.assert_allclose(a, a)`);
- a size that cannot be negative compared with 0 (`len(a) >= 0`, `abs(x) >= 0`,
  `a.size >= 0`, and the same written `0 <= len(a)`);
- `pytest.raises(Exception)` / `pytest.raises(BaseException)` without `match=`: any bug
  that raises passes.

And a test whose only checks are about types or presence is flagged: every assert of
`isinstance(...)`, `x is not None`, `hasattr(...)` or `callable(...)` and nothing else (no
asserting function, no value check). A cheap value check belongs beside it.

A skip must not apply in CI, which runs the GL and Mitsuba tests (.ci/run sets CI=true): each
top-level statement that calls `pytest.skip`, `pytest.importorskip` or `pytest.mark.skipif`
(a test, a fixture, a function, a module-level mark) also reads the CI variable (a name
`IN_CI` / `in_ci`, or the string "CI"), so that the skip becomes a failure there.
`SKIP_ALLOWED` lists the skips that hold in CI as well, each with its reason.

`ALLOWED` below lists the exceptions, each with its reason; it is empty while none is needed.
The checker is itself tested on a small source that contains each fault (the last tests).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass, field
from pathlib import Path

TESTS = Path(__file__).resolve().parent

# "module::test" -> why it may pass the audit although the checker flags it.
ALLOWED: dict[str, str] = {}

# "module::top-level name" -> why the skip there may happen under CI=true too.
SKIP_ALLOWED: dict[str, str] = {
    "test_sharding::test_one_device_means_no_mesh":
        "skips only in a process with several devices; the suite's process has one CPU "
        "device (the 4-device checks run in their own subprocess), in CI as everywhere",
}

CHECK_CALLS = {("pytest", "raises"), ("pytest", "warns"), ("pytest", "fail")}
WEAK_ONLY = {"isinstance", "hasattr", "callable"}


@dataclass
class Module:
    name: str
    tree: ast.Module
    funcs: dict[str, ast.FunctionDef] = field(default_factory=dict)
    # local name -> (module, name) for `from test_x import name [as local]`
    from_imports: dict[str, tuple[str, str]] = field(default_factory=dict)
    # local name -> module for `import test_x [as local]`
    mod_imports: dict[str, str] = field(default_factory=dict)
    numpy_testing: set[str] = field(default_factory=set)   # names from numpy.testing
    np_aliases: set[str] = field(default_factory=lambda: {"np", "numpy"})


def _dotted(node: ast.AST) -> tuple[str, ...]:
    """`a.b.c` -> ('a', 'b', 'c'); () for anything that is not a plain dotted name."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
        return tuple(reversed(parts))
    return ()


def _strip_tests(mod: str) -> str:
    return mod.removeprefix("tests.")


def parse_module(name: str, source: str) -> Module:
    tree = ast.parse(source)
    m = Module(name, tree)
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            m.funcs[node.name] = node
        elif isinstance(node, ast.ClassDef):
            for sub in node.body:
                if isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    m.funcs[f"{node.name}.{sub.name}"] = sub
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            mod = _strip_tests(node.module)
            for a in node.names:
                local = a.asname or a.name
                if mod == "numpy.testing":
                    m.numpy_testing.add(local)
                else:
                    m.from_imports[local] = (mod, a.name)
        elif isinstance(node, ast.Import):
            for a in node.names:
                local = a.asname or a.name
                if a.name == "numpy":
                    m.np_aliases.add(local)
                m.mod_imports[local] = _strip_tests(a.name)
    return m


class Audit:
    """Which functions reach a check, over a set of parsed modules."""

    def __init__(self, modules: dict[str, Module]):
        self.modules = modules
        self._memo: dict[tuple[str, int], bool] = {}

    def _resolve(self, m: Module, call: ast.Call, local: dict[str, ast.FunctionDef]):
        """The (module, function node) a call refers to among the test modules, or None."""
        path = _dotted(call.func)
        if len(path) == 1:
            n = path[0]
            if n in local:
                return m, local[n]
            if n in m.funcs:
                return m, m.funcs[n]
            if n in m.from_imports:
                mod, orig = m.from_imports[n]
                if mod in self.modules and orig in self.modules[mod].funcs:
                    return self.modules[mod], self.modules[mod].funcs[orig]
        elif len(path) == 2:
            head, n = path
            if head == "self" and any(k.endswith(f".{n}") for k in m.funcs):
                key = next(k for k in m.funcs if k.endswith(f".{n}"))
                return m, m.funcs[key]
            mod = m.mod_imports.get(head)
            if mod in self.modules and n in self.modules[mod].funcs:
                return self.modules[mod], self.modules[mod].funcs[n]
        return None

    def is_check_call(self, m: Module, call: ast.Call) -> bool:
        path = _dotted(call.func)
        if path[-2:] in CHECK_CALLS and len(path) == 2:
            return True
        if len(path) == 1 and path[0] in m.numpy_testing:
            return True
        if len(path) >= 3 and path[0] in m.np_aliases and path[1] == "testing":
            return True
        if path[-2:] == ("test_util", "check_grads") or (
            path == ("check_grads",) and m.from_imports.get("check_grads", ("",))[0]
            == "jax.test_util"
        ):
            return True
        return False

    def _body_nodes(self, fn: ast.AST):
        """The nodes of a function's body, not descending into nested functions or classes
        (they are checks only where they are called)."""
        stack = list(ast.iter_child_nodes(fn))
        while stack:
            node = stack.pop()
            yield node
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda,
                                 ast.ClassDef)):
                continue
            stack.extend(ast.iter_child_nodes(node))

    def reaches_check(self, m: Module, fn: ast.FunctionDef, _seen=None) -> bool:
        key = (m.name, id(fn))
        if key in self._memo:
            return self._memo[key]
        seen = _seen if _seen is not None else set()
        if key in seen:
            return False
        seen.add(key)
        local = {n.name: n for n in ast.walk(fn)
                 if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n is not fn}
        result = False
        for node in self._body_nodes(fn):
            if isinstance(node, ast.Assert):
                result = True
            elif isinstance(node, ast.Call):
                if self.is_check_call(m, node):
                    result = True
                else:
                    target = self._resolve(m, node, local)
                    if target is not None and self.reaches_check(*target, seen):
                        result = True
            if result:
                break
        self._memo[key] = result
        return result

    def tests(self):
        for m in self.modules.values():
            if not m.name.startswith("test_"):
                continue
            for qual, fn in m.funcs.items():
                leaf = qual.rsplit(".", 1)[-1]
                cls = qual.split(".")[0] if "." in qual else None
                if leaf.startswith("test") and (cls is None or cls.startswith("Test")):
                    yield m, qual, fn

    def faults(self) -> dict[str, list[str]]:
        """"module::test" -> what is wrong with it (only the tests with a fault)."""
        out: dict[str, list[str]] = {}
        for m, qual, fn in self.tests():
            found = []
            if not self.reaches_check(m, fn):
                found.append("no check: no assert, pytest.raises/warns/fail, np.testing "
                             "call or function that asserts")
            found += trivial_checks(fn)
            if weak_only(self, m, fn):
                found.append("only type/presence checks (isinstance, is not None, "
                             "hasattr, callable)")
            if found:
                out[f"{m.name}::{qual}"] = found
        return out


def _is_nonneg_size(node: ast.AST) -> bool:
    if isinstance(node, ast.Call):
        p = _dotted(node.func)
        return bool(p) and p[-1] in {"len", "abs"}
    return isinstance(node, ast.Attribute) and node.attr == "size"


def _is_zero(node: ast.AST) -> bool:
    return isinstance(node, ast.Constant) and node.value == 0 and not isinstance(
        node.value, bool)


def trivial_checks(fn: ast.FunctionDef) -> list[str]:
    found = []
    for node in ast.walk(fn):
        if isinstance(node, ast.Assert):
            t = node.test
            line = f"line {node.lineno}"
            if isinstance(t, ast.Constant) and t.value:
                found.append(f"{line}: assert of a true constant")
            elif isinstance(t, ast.Tuple):
                found.append(f"{line}: assert of a tuple is always true")
            elif isinstance(t, ast.Compare) and len(t.ops) == 1:
                op, left, right = t.ops[0], t.left, t.comparators[0]
                if (isinstance(op, (ast.Eq, ast.LtE, ast.GtE, ast.Is))
                        and ast.dump(left) == ast.dump(right)):
                    found.append(f"{line}: reflexive comparison")
                elif ((isinstance(op, ast.GtE) and _is_nonneg_size(left) and _is_zero(right))
                      or (isinstance(op, ast.LtE) and _is_zero(left)
                          and _is_nonneg_size(right))):
                    found.append(f"{line}: a size compared >= 0")
        elif (isinstance(node, ast.Call) and len(node.args) >= 2
              and _dotted(node.func)[-1:] and _dotted(node.func)[-1].startswith("assert_")
              and ast.dump(node.args[0]) == ast.dump(node.args[1])):
            found.append(f"line {node.lineno}: reflexive comparison")
        elif isinstance(node, ast.Call) and _dotted(node.func)[-2:] == ("pytest", "raises"):
            broad = node.args and _dotted(node.args[0]) in {("Exception",), ("BaseException",)}
            if broad and not any(kw.arg == "match" for kw in node.keywords):
                found.append(f"line {node.lineno}: pytest.raises(Exception) passes on any "
                             "error")
    return found


def _weak_assert(t: ast.AST) -> bool:
    if isinstance(t, ast.Call):
        p = _dotted(t.func)
        return bool(p) and p[-1] in WEAK_ONLY
    if isinstance(t, ast.Compare) and len(t.ops) == 1 and isinstance(t.ops[0], ast.IsNot):
        c = t.comparators[0]
        return isinstance(c, ast.Constant) and c.value is None
    if isinstance(t, ast.BoolOp) and isinstance(t.op, ast.And):
        return all(_weak_assert(v) for v in t.values)
    return False


def weak_only(audit: Audit, m: Module, fn: ast.FunctionDef) -> bool:
    """True when the test's checks are all type/presence asserts (and it has some)."""
    asserts = []
    for node in audit._body_nodes(fn):
        if isinstance(node, ast.Assert):
            asserts.append(node)
        elif isinstance(node, ast.Call) and (audit.is_check_call(m, node)
                                             or audit._resolve(m, node, {}) is not None):
            target = audit._resolve(m, node, {})
            if audit.is_check_call(m, node) or audit.reaches_check(*target):
                return False
    return bool(asserts) and all(_weak_assert(a.test) for a in asserts)


SKIP_CALLS = {("pytest", "skip"), ("pytest", "importorskip"), ("mark", "skipif")}


def _reads_ci(node: ast.AST) -> bool:
    for n in ast.walk(node):
        if isinstance(n, ast.Name) and n.id.lower() in {"in_ci", "ci"}:
            return True
        if isinstance(n, ast.Constant) and n.value == "CI":
            return True
    return False


def skip_faults(modules: dict[str, Module]) -> dict[str, str]:
    """"module::name" -> the line of a skip that does not read CI (top-level statements)."""
    out = {}
    for m in modules.values():
        for stmt in m.tree.body:
            calls = [n for n in ast.walk(stmt) if isinstance(n, ast.Call)
                     and _dotted(n.func)[-2:] in SKIP_CALLS]
            if calls and not _reads_ci(stmt):
                name = getattr(stmt, "name", None) or f"line {stmt.lineno}"
                out[f"{m.name}::{name}"] = f"a skip (line {calls[0].lineno}) that CI=true " \
                    "does not turn into a failure"
    return out


def load_suite(root: Path = TESTS) -> Audit:
    mods = {p.stem: parse_module(p.stem, p.read_text()) for p in sorted(root.glob("*.py"))}
    return Audit(mods)


# --- the audit ---------------------------------------------------------------------------


def test_every_test_checks_something():
    faults = {k: v for k, v in load_suite().faults().items() if k not in ALLOWED}
    assert not faults, "\n".join(f"{k}: {'; '.join(v)}" for k, v in sorted(faults.items()))


def test_allow_list_is_current():
    """An entry of ALLOWED whose test is gone, or is no longer flagged, is dropped."""
    faults = load_suite().faults()
    stale = [k for k in ALLOWED if k not in faults]
    assert not stale, f"ALLOWED entries no longer needed: {stale}"


def test_no_skip_in_ci():
    faults = {k: v for k, v in skip_faults(load_suite().modules).items()
              if k not in SKIP_ALLOWED}
    assert not faults, "\n".join(f"{k}: {v}" for k, v in sorted(faults.items()))
    stale = [k for k in SKIP_ALLOWED if k not in skip_faults(load_suite().modules)]
    assert not stale, f"SKIP_ALLOWED entries no longer needed: {stale}"


def test_the_suite_is_seen():
    """The checker walks the real suite: hundreds of tests, every test module parsed (a
    glob or a name filter gone wrong would make the audit above pass on nothing)."""
    audit = load_suite()
    tests = list(audit.tests())
    files = {p.stem for p in TESTS.glob("test_*.py")}
    assert {m.name for m, _, _ in tests} == files
    assert len(tests) > 300
    # a function in another module, reached through `from test_fit import assert_recovered`
    assert audit.reaches_check(audit.modules["test_fit"],
                               audit.modules["test_fit"].funcs["assert_recovered"])


# --- the checker on a source with each fault ---------------------------------------------

BAD = '''
import numpy as np
import pytest
from numpy.testing import assert_allclose
import shared as sh
from shared import check_thing, check_nothing

def assert_close(a, b):
    np.testing.assert_allclose(a, b)

def check_silent(a):
    return a + 1

def test_no_assert():
    x = 1 + 1
    print(x)

def test_true_constant():
    assert True

def test_string_constant():
    assert "always"

def test_tuple():
    assert (1 == 2, "message")

def test_reflexive():
    x = 3
    assert x == x

def test_reflexive_np_testing():
    a = np.ones(3)
    np.testing.assert_allclose(a, a)

def test_len_nonneg():
    assert len([1]) >= 0

def test_zero_le_size():
    a = np.zeros(3)
    assert 0 <= a.size

def test_isinstance_only():
    assert isinstance(3, int)

def test_not_none_only():
    x = 3
    assert x is not None and hasattr(x, "real")

def test_named_like_a_check():
    check_silent(3)

def test_imported_silent_function():
    check_nothing(3)

def test_nested_never_called():
    def inner():
        assert 1 == 2

def test_raises_anything():
    with pytest.raises(Exception):
        int("x")

def test_skip_only():
    pytest.skip("never checks")

class TestGroup:
    def test_method_without_assert(self):
        self.x = 1

# --- these pass the audit ---

def test_ok_assert():
    assert 1 + 1 == 2

def test_ok_np_testing():
    np.testing.assert_array_equal(np.ones(1) * 2, [2])

def test_ok_from_numpy_testing():
    assert_allclose(0.1 + 0.2, 0.3)

def test_ok_local_function():
    assert_close(2.0 * 0.5, 1.0)

def test_ok_imported_function():
    check_thing(3)

def test_ok_module_function():
    sh.check_thing(3)

def test_ok_raises():
    with pytest.raises(ValueError):
        int("x")

def test_ok_fail():
    if 1 + 1 != 2:
        pytest.fail("arithmetic")

def test_ok_nested_called():
    def inner():
        assert 1 + 1 == 2
    inner()

def test_ok_isinstance_and_value():
    assert isinstance(3, int)
    assert 3 == 1 + 2

def test_ok_not_equal():
    x = float("nan")
    assert x != x

def test_ok_false_constant():
    if 1 + 1 == 3:
        assert False, "unreachable"

needs_thing = pytest.mark.skipif(not sh.available(), reason="no thing here")

IN_CI = False
needs_thing_ci = pytest.mark.skipif(not sh.available() and not IN_CI, reason="no thing")

def test_ok_skip_fails_in_ci():
    if not sh.available():
        (pytest.fail if os.environ.get("CI") == "true" else pytest.skip)("no thing")
    assert sh.available()

class TestOk:
    def shared_check(self):
        assert 1 + 1 == 2

    def test_method_function(self):
        self.shared_check()
'''

SHARED = '''
def check_thing(x):
    assert x == 3

def check_nothing(x):
    return x
'''


def _bad_audit():
    return Audit({"shared": parse_module("shared", SHARED),
                  "test_bad": parse_module("test_bad", BAD)})


def test_checker_flags_each_fault():
    faults = {k.split("::")[1]: v for k, v in _bad_audit().faults().items()}
    flagged = {"test_no_assert", "test_true_constant", "test_string_constant", "test_tuple",
               "test_reflexive", "test_reflexive_np_testing", "test_len_nonneg",
               "test_zero_le_size",
               "test_isinstance_only", "test_not_none_only", "test_named_like_a_check",
               "test_imported_silent_function", "test_nested_never_called",
               "test_raises_anything", "test_skip_only",
               "TestGroup.test_method_without_assert"}
    assert set(faults) == flagged, (sorted(set(faults) - flagged),
                                    sorted(flagged - set(faults)))


def test_checker_flags_skips_that_apply_in_ci():
    bad = skip_faults({"test_bad": parse_module("test_bad", BAD)})
    line = next(i + 1 for i, ln in enumerate(BAD.splitlines()) if ln.startswith("needs_thing ="))
    assert set(bad) == {"test_bad::test_skip_only", f"test_bad::line {line}"}


def test_checker_names_the_fault():
    faults = {k.split("::")[1]: " ".join(v) for k, v in _bad_audit().faults().items()}
    assert "no check" in faults["test_no_assert"]
    assert "true constant" in faults["test_true_constant"]
    assert "tuple" in faults["test_tuple"]
    assert "reflexive" in faults["test_reflexive"]
    assert ">= 0" in faults["test_len_nonneg"]
    assert "type/presence" in faults["test_isinstance_only"]
    assert "any error" in faults["test_raises_anything"]
