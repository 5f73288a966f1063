"""A checker and interpreter for the subset of IEC 61131-3 Structured Text that ``gangue plc pack`` writes.

No open-source IEC 61131-3 compiler installs on these machines (Debian has no matiec, PyPI no compiler),
so the tests check the generated ST with this: a lark grammar of the subset (TYPE/STRUCT, FUNCTION,
FUNCTION_BLOCK, VAR sections with RETAIN and CONSTANT, ARRAY, assignments, IF/ELSIF/ELSE, FOR, FB calls
with formal parameters, function calls, the operators by IEC precedence, integer/based/REAL/TIME/BOOL
literals), then a semantic pass (every name declared, every field of a STRUCT it is read from, no
assignment to a constant or an input, the elementary types of both sides of an operator agree as a
strict IEC compiler wants), then an interpreter that runs a FUNCTION_BLOCK scan by scan: TON and R_TRIG,
the ``*_TO_*`` conversions, SHL/SHR, range-checked integer arithmetic (an overflow is an error, not a
wrap) and a warm restart that keeps only the VAR RETAIN variables.

``load(text)`` parses and checks (``StError`` on any fault, with the line); ``Program.instance(name)``
gives an ``FbInstance`` to ``scan`` with inputs set and the VAR_IN_OUT bound to a Python list.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from lark import Lark, Token, Tree
from lark.exceptions import LarkError

GRAMMAR = r"""
start: pou+
?pou: type_decl | function | function_block

type_decl: _TYPE struct_decl+ _END_TYPE
struct_decl: NAME ":" _STRUCT var_line+ _END_STRUCT ";"

function: _FUNCTION NAME ":" type_ref var_block* stmt_list _END_FUNCTION
function_block: _FUNCTION_BLOCK NAME var_block* stmt_list _END_FUNCTION_BLOCK

var_block: VAR_KIND QUALIFIER? var_line* _END_VAR
VAR_KIND.2: /VAR_INPUT\b/i | /VAR_OUTPUT\b/i | /VAR_IN_OUT\b/i | /VAR\b/i
QUALIFIER.2: /RETAIN\b/i | /CONSTANT\b/i
var_line: NAME ":" type_ref [":=" expr] ";"
?type_ref: NAME | array_type
array_type: _ARRAY "[" expr ".." expr "]" _OF NAME

stmt_list: stmt*
?stmt: assign | if_stmt | for_stmt | call_stmt
assign: lvalue ":=" expr ";"
if_stmt: _IF expr _THEN stmt_list elsif* [_ELSE stmt_list] _END_IF ";"
elsif: _ELSIF expr _THEN stmt_list
for_stmt: _FOR NAME ":=" expr _TO expr [_BY expr] _DO stmt_list _END_FOR ";"
call_stmt: NAME "(" [param ("," param)*] ")" ";"
param: NAME ":=" expr

?expr: xor_expr | expr _OR xor_expr -> or_
?xor_expr: and_expr | xor_expr _XOR and_expr -> xor_
?and_expr: eq_expr | and_expr _AND eq_expr -> and_
?eq_expr: rel_expr | eq_expr EQ_OP rel_expr -> compare
?rel_expr: add_expr | rel_expr REL_OP add_expr -> compare
?add_expr: mul_expr | add_expr ADD_OP mul_expr -> arith
?mul_expr: unary | mul_expr MUL_OP unary -> arith
?unary: primary | _NOT unary -> not_ | "-" unary -> neg
?primary: literal | lvalue | func_call | "(" expr ")"
func_call: NAME "(" [expr ("," expr)*] ")"
lvalue: NAME selector*
?selector: "." NAME -> field | "[" expr "]" -> index

?literal: TIME_LIT -> time_lit | REAL_LIT -> real_lit | BASED_INT -> based_lit | INT_LIT -> int_lit
        | _TRUE -> true_lit | _FALSE -> false_lit

EQ_OP.3: "<>" | "="
REL_OP: "<=" | ">=" | "<" | ">"
ADD_OP: "+" | "-"
MUL_OP: "*" | "/" | /MOD\b/i
TIME_LIT.3: /T#(\d+(MS|S|M|H))+/i
REAL_LIT.2: /\d+\.\d+([eE][+-]?\d+)?/
BASED_INT.2: /(2|8|16)#[0-9A-Fa-f_]+/
INT_LIT: /\d+/

_TYPE.2: /TYPE\b/i
_END_TYPE.2: /END_TYPE\b/i
_STRUCT.2: /STRUCT\b/i
_END_STRUCT.2: /END_STRUCT\b/i
_FUNCTION.2: /FUNCTION\b/i
_END_FUNCTION.2: /END_FUNCTION\b/i
_FUNCTION_BLOCK.2: /FUNCTION_BLOCK\b/i
_END_FUNCTION_BLOCK.2: /END_FUNCTION_BLOCK\b/i
_END_VAR.2: /END_VAR\b/i
_ARRAY.2: /ARRAY\b/i
_OF.2: /OF\b/i
_IF.2: /IF\b/i
_THEN.2: /THEN\b/i
_ELSIF.2: /ELSIF\b/i
_ELSE.2: /ELSE\b/i
_END_IF.2: /END_IF\b/i
_FOR.2: /FOR\b/i
_TO.2: /TO\b/i
_BY.2: /BY\b/i
_DO.2: /DO\b/i
_END_FOR.2: /END_FOR\b/i
_OR.2: /OR\b/i
_XOR.2: /XOR\b/i
_AND.2: /AND\b/i
_NOT.2: /NOT\b/i
_TRUE.2: /TRUE\b/i
_FALSE.2: /FALSE\b/i
NAME: /[A-Za-z_][A-Za-z0-9_]*/

COMMENT: /\(\*(.|\n)*?\*\)/
%import common.WS
%ignore WS
%ignore COMMENT
"""

_PARSER = Lark(GRAMMAR, parser="lalr", lexer="contextual", propagate_positions=True)

# Elementary types: integers (range), bit strings (width), REAL, TIME (ms), BOOL.
INT_RANGES: dict[str, tuple[int, int]] = {
    "SINT": (-(1 << 7), (1 << 7) - 1),
    "INT": (-(1 << 15), (1 << 15) - 1),
    "DINT": (-(1 << 31), (1 << 31) - 1),
    "USINT": (0, (1 << 8) - 1),
    "UINT": (0, (1 << 16) - 1),
    "UDINT": (0, (1 << 32) - 1),
}
BIT_WIDTHS: dict[str, int] = {"BYTE": 8, "WORD": 16, "DWORD": 32}
ELEMENTARY = {*INT_RANGES, *BIT_WIDTHS, "BOOL", "REAL", "TIME"}
LIT_INT = "<integer literal>"
LIT_REAL = "<real literal>"
STD_FBS: dict[str, dict[str, str]] = {  # standard FB -> member -> type
    "TON": {"IN": "BOOL", "PT": "TIME", "Q": "BOOL", "ET": "TIME"},
    "R_TRIG": {"CLK": "BOOL", "Q": "BOOL"},
}
STD_FB_INPUTS: dict[str, set[str]] = {"TON": {"IN", "PT"}, "R_TRIG": {"CLK"}}
_CONV = re.compile(r"^([A-Z]+)_TO_([A-Z]+)$")


class StError(Exception):
    """The ST does not parse, does not check, or failed while it ran."""


# --------------------------------------------------------------------------------------------------
# Declarations


@dataclass
class VarDecl:
    name: str  # as written
    type: Any  # str (elementary, struct, FB) or ArrayType
    kind: str  # VAR_INPUT, VAR_OUTPUT, VAR_IN_OUT, VAR
    qualifier: str  # "", RETAIN, CONSTANT
    init: Any  # Tree or None
    line: int


@dataclass(frozen=True)
class ArrayType:
    low: int
    high: int
    element: str


@dataclass
class Pou:
    name: str
    kind: str  # FUNCTION or FUNCTION_BLOCK
    result: Any  # return type of a FUNCTION
    variables: dict[str, VarDecl]  # keyed by upper-case name
    body: Tree
    inputs: list[str] = field(default_factory=list)  # VAR_INPUT in order (upper case)


@dataclass
class Program:
    structs: dict[str, dict[str, Any]]  # upper name -> upper field -> type
    pous: dict[str, Pou]

    def instance(self, name: str) -> FbInstance:
        pou = self.pous.get(name.upper())
        if pou is None or pou.kind != "FUNCTION_BLOCK":
            raise StError(f"no FUNCTION_BLOCK {name}")
        return FbInstance(self, pou)


def load(text: str) -> Program:
    """Parse and check ``text``; ``StError`` names the first fault and its line."""
    try:
        tree = _PARSER.parse(text)
    except LarkError as exc:
        raise StError(f"syntax: {exc}") from exc
    prog = Program(structs={}, pous={})
    for node in tree.children:
        if node.data == "type_decl":
            for sd in node.children:
                name = str(sd.children[0])
                fields: dict[str, Any] = {}
                for vl in sd.children[1:]:
                    fname, ftype, _init = _var_line(prog, vl)
                    fields[fname.upper()] = ftype
                _unique(prog, name, sd)
                prog.structs[name.upper()] = fields
        else:
            pou = _pou(prog, node)
            _unique(prog, pou.name, node)
            prog.pous[pou.name.upper()] = pou
    for s in prog.structs.values():
        for t in s.values():
            _check_type(prog, t, tree)
    for pou in prog.pous.values():
        Checker(prog, pou).run()
    return prog


def _unique(prog: Program, name: str, node: Tree) -> None:
    if name.upper() in prog.structs or name.upper() in prog.pous:
        raise StError(f"line {node.meta.line}: {name} is declared twice")


def _var_line(prog: Program, vl: Tree) -> tuple[str, Any, Any]:
    name_tok, type_node, init = vl.children
    return str(name_tok), _type_of(type_node), init


def _type_of(node: Any) -> Any:
    if isinstance(node, Token):
        return str(node).upper()
    low, high, elem = node.children
    return ArrayType(_const_int(low), _const_int(high), str(elem).upper())


def _const_int(node: Any) -> int:
    if isinstance(node, Tree) and node.data == "int_lit":
        return int(node.children[0])
    if isinstance(node, Tree) and node.data == "neg":
        return -_const_int(node.children[0])
    raise StError(f"line {node.meta.line}: array bounds must be integer literals")


def _check_type(prog: Program, t: Any, where: Any) -> None:
    name = t.element if isinstance(t, ArrayType) else t
    known = name in ELEMENTARY or name in prog.structs or name in STD_FBS or name in prog.pous
    if not known:
        line = getattr(getattr(where, "meta", None), "line", "?")
        raise StError(f"line {line}: unknown type {name}")


def _pou(prog: Program, node: Tree) -> Pou:
    kind = "FUNCTION" if node.data == "function" else "FUNCTION_BLOCK"
    children = list(node.children)
    name = str(children.pop(0))
    result = _type_of(children.pop(0)) if kind == "FUNCTION" else None
    body = children.pop()
    variables: dict[str, VarDecl] = {}
    inputs: list[str] = []
    for block in children:
        parts = list(block.children)
        vkind = str(parts.pop(0)).upper()
        qual = str(parts.pop(0)).upper() if parts and isinstance(parts[0], Token) else ""
        for vl in parts:
            vname, vtype, init = _var_line(prog, vl)
            if vname.upper() in variables:
                raise StError(f"line {vl.meta.line}: {vname} is declared twice in {name}")
            variables[vname.upper()] = VarDecl(vname, vtype, vkind, qual, init, vl.meta.line)
            if vkind == "VAR_INPUT":
                inputs.append(vname.upper())
            if qual == "CONSTANT" and init is None:
                raise StError(f"line {vl.meta.line}: constant {vname} has no value")
    return Pou(name, kind, result, variables, body, inputs)


# --------------------------------------------------------------------------------------------------
# Semantic check (static types)


def _unify(a: str, b: str, line: int, op: str) -> str:
    if a == b:
        return a
    for lit, other in ((a, b), (b, a)):
        if lit == LIT_INT and (other in INT_RANGES or other in BIT_WIDTHS or other == LIT_REAL or other == "REAL"):
            return other if other != LIT_REAL else LIT_REAL
        if lit == LIT_REAL and other == "REAL":
            return "REAL"
    raise StError(f"line {line}: {op} between {a} and {b}")


def _assignable(target: Any, value: str) -> bool:
    if target == value:
        return True
    if value == LIT_INT:
        return target in INT_RANGES or target in BIT_WIDTHS or target == "REAL"
    return value == LIT_REAL and target == "REAL"


class Checker:
    """Static pass over one POU: names, fields, constants, operand types."""

    def __init__(self, prog: Program, pou: Pou) -> None:
        self.prog = prog
        self.pou = pou

    def run(self) -> None:
        for v in self.pou.variables.values():
            _check_type(self.prog, v.type, None)
            if v.init is not None:
                t = self.expr(v.init)
                if not _assignable(v.type, t):
                    raise StError(f"line {v.line}: {v.name} : {v.type} cannot start as {t}")
        self.stmts(self.pou.body)

    def var(self, tok: Token) -> VarDecl | None:
        name = str(tok).upper()
        if self.pou.kind == "FUNCTION" and name == self.pou.name.upper():
            return VarDecl(self.pou.name, self.pou.result, "VAR_OUTPUT", "", None, tok.line or 0)
        return self.pou.variables.get(name)

    def lvalue_type(self, node: Tree, writing: bool) -> Any:
        head = node.children[0]
        decl = self.var(head)
        if decl is None:
            raise StError(f"line {head.line}: undeclared variable {head}")
        if writing and decl.qualifier == "CONSTANT":
            raise StError(f"line {head.line}: assignment to the constant {head}")
        if writing and decl.kind == "VAR_INPUT" and len(node.children) == 1:
            raise StError(f"line {head.line}: assignment to the input {head}")
        t: Any = decl.type
        for sel in node.children[1:]:
            if sel.data == "index":
                if not isinstance(t, ArrayType):
                    raise StError(f"line {head.line}: {head} is not an array")
                it = self.expr(sel.children[0])
                if it not in INT_RANGES and it != LIT_INT:
                    raise StError(f"line {head.line}: array index of type {it}")
                t = t.element
            else:
                member = str(sel.children[0]).upper()
                members = self.prog.structs.get(t) if isinstance(t, str) else None
                if members is None and isinstance(t, str):
                    members = STD_FBS.get(t)
                    if members is not None and writing:
                        raise StError(f"line {head.line}: {head}.{sel.children[0]} is an output of {t}")
                if members is None or member not in members:
                    raise StError(f"line {head.line}: {t} has no member {sel.children[0]}")
                t = members[member]
        return t

    def stmts(self, node: Tree) -> None:
        for st in node.children:
            getattr(self, f"st_{st.data}")(st)

    def st_assign(self, node: Tree) -> None:
        target, value = node.children
        tt = self.lvalue_type(target, writing=True)
        vt = self.expr(value)
        if not _assignable(tt, vt):
            raise StError(f"line {node.meta.line}: cannot assign {vt} to {tt}")

    def cond(self, node: Tree) -> None:
        if self.expr(node) != "BOOL":
            raise StError(f"line {node.meta.line}: condition is not BOOL")

    def st_if_stmt(self, node: Tree) -> None:
        ch = node.children
        self.cond(ch[0])
        self.stmts(ch[1])
        for part in ch[2:]:
            if part is None:
                continue
            if part.data == "elsif":
                self.cond(part.children[0])
                self.stmts(part.children[1])
            else:
                self.stmts(part)

    def st_for_stmt(self, node: Tree) -> None:
        var, start, stop, step, body = node.children
        decl = self.var(var)
        if decl is None:
            raise StError(f"line {var.line}: undeclared variable {var}")
        if decl.type not in INT_RANGES:
            raise StError(f"line {var.line}: FOR variable {var} is not an integer")
        for e in (start, stop, step):
            if e is not None:
                _unify(decl.type, self.expr(e), node.meta.line, "FOR bound")
        self.stmts(body)

    def st_call_stmt(self, node: Tree) -> None:
        head = node.children[0]
        decl = self.var(head)
        if decl is None:
            raise StError(f"line {head.line}: undeclared FB instance {head}")
        fb = decl.type
        if fb in STD_FBS:
            members, inputs = STD_FBS[fb], STD_FB_INPUTS[fb]
        elif isinstance(fb, str) and fb in self.prog.pous and self.prog.pous[fb].kind == "FUNCTION_BLOCK":
            target = self.prog.pous[fb]
            members = {k: v.type for k, v in target.variables.items()}
            inputs = set(target.inputs)
        else:
            raise StError(f"line {head.line}: {head} is not a function block instance")
        for p in node.children[1:]:
            if p is None:
                continue
            pname = str(p.children[0]).upper()
            if pname not in inputs:
                raise StError(f"line {head.line}: {fb} has no input {p.children[0]}")
            vt = self.expr(p.children[1])
            if not _assignable(members[pname], vt):
                raise StError(f"line {head.line}: {fb}.{p.children[0]} is {members[pname]}, given {vt}")

    def expr(self, node: Any) -> Any:
        kind = node.data
        line = node.meta.line if hasattr(node, "meta") and not node.meta.empty else 0
        if kind == "int_lit" or kind == "based_lit":
            return LIT_INT
        if kind == "real_lit":
            return LIT_REAL
        if kind == "time_lit":
            return "TIME"
        if kind in ("true_lit", "false_lit"):
            return "BOOL"
        if kind == "lvalue":
            return self.lvalue_type(node, writing=False)
        if kind == "func_call":
            return self.call(node)
        if kind == "not_":
            t = self.expr(node.children[0])
            if t != "BOOL" and t not in BIT_WIDTHS:
                raise StError(f"line {line}: NOT of {t}")
            return t
        if kind == "neg":
            t = self.expr(node.children[0])
            if t not in (LIT_INT, LIT_REAL, "REAL", "SINT", "INT", "DINT"):
                raise StError(f"line {line}: minus of {t}")
            return t
        if kind in ("or_", "xor_", "and_"):
            a, b = (self.expr(c) for c in node.children)
            t = _unify(a, b, line, kind.rstrip("_").upper())
            if t != "BOOL" and t not in BIT_WIDTHS and t != LIT_INT:
                raise StError(f"line {line}: {kind.rstrip('_').upper()} of {t}")
            return t
        if kind == "compare":
            a, op, b = node.children
            _unify(self.expr(a), self.expr(b), line, str(op))
            return "BOOL"
        if kind == "arith":
            a, op, b = node.children
            t = _unify(self.expr(a), self.expr(b), line, str(op))
            if t not in INT_RANGES and t not in ("REAL", LIT_INT, LIT_REAL):
                raise StError(f"line {line}: {op} on {t}")
            return t
        raise StError(f"line {line}: unsupported expression {kind}")

    def call(self, node: Tree) -> Any:
        head = node.children[0]
        name = str(head).upper()
        args = [self.expr(a) for a in node.children[1:] if a is not None]
        m = _CONV.match(name)
        if m and m.group(1) in ELEMENTARY and m.group(2) in ELEMENTARY:
            if len(args) != 1 or not _assignable(m.group(1), args[0]):
                raise StError(f"line {head.line}: {name} takes one {m.group(1)}, given {args}")
            return m.group(2)
        if name in ("SHL", "SHR"):
            if len(args) != 2 or args[0] not in BIT_WIDTHS or args[1] not in (LIT_INT, *INT_RANGES):
                raise StError(f"line {head.line}: {name} takes a bit string and a count, given {args}")
            return args[0]
        fn = self.prog.pous.get(name)
        if fn is None or fn.kind != "FUNCTION":
            raise StError(f"line {head.line}: undeclared function {head}")
        if len(args) != len(fn.inputs):
            raise StError(f"line {head.line}: {head} takes {len(fn.inputs)} arguments, given {len(args)}")
        for arg, pname in zip(args, fn.inputs, strict=True):
            if not _assignable(fn.variables[pname].type, arg):
                raise StError(f"line {head.line}: {head}.{pname} is {fn.variables[pname].type}, given {arg}")
        return fn.result


# --------------------------------------------------------------------------------------------------
# Interpreter


def _default(prog: Program, t: Any) -> Any:
    if isinstance(t, ArrayType):
        return [_default(prog, t.element) for _ in range(t.high - t.low + 1)]
    if t == "BOOL":
        return False
    if t == "REAL":
        return 0.0
    if t in INT_RANGES or t in BIT_WIDTHS or t == "TIME":
        return 0
    if t in prog.structs:
        return {k: _default(prog, v) for k, v in prog.structs[t].items()}
    if t == "TON":
        return {"IN": False, "PT": 0, "Q": False, "ET": 0, "_start": None}
    if t == "R_TRIG":
        return {"CLK": False, "Q": False, "_mem": False}
    raise StError(f"no default for {t}")


def _fit(t: Any, value: Any, line: int) -> Any:
    """Range-check an integer for its type (an overflow is an error, as a careful PLC program avoids it)."""
    if t in INT_RANGES:
        lo, hi = INT_RANGES[t]
        if not lo <= value <= hi:
            raise StError(f"line {line}: {value} overflows {t}")
    elif t in BIT_WIDTHS and not 0 <= value < (1 << BIT_WIDTHS[t]):
        raise StError(f"line {line}: {value} does not fit {t}")
    return value


def _convert(src: str, dst: str, value: Any, line: int) -> Any:
    if dst == "REAL":
        return float(value)
    if dst == "BOOL":
        return bool(value)
    if src in BIT_WIDTHS or dst in BIT_WIDTHS:  # bit strings: the bits, cut or padded to the width
        bits = BIT_WIDTHS.get(dst) or (32 if INT_RANGES[dst][1] > 0xFFFF else 16 if INT_RANGES[dst][1] > 0xFF else 8)
        raw = int(value) & ((1 << bits) - 1)
        if dst in INT_RANGES and INT_RANGES[dst][0] < 0 and raw >= 1 << (bits - 1):
            raw -= 1 << bits
        return raw
    return _fit(dst, int(value), line)


class FbInstance:
    """One instance of a FUNCTION_BLOCK: ``set`` inputs, ``bind`` the VAR_IN_OUT, ``scan(now_ms)``, ``get``."""

    def __init__(self, prog: Program, pou: Pou) -> None:
        self.prog = prog
        self.pou = pou
        self.refs: dict[str, list[Any]] = {}
        self.now_ms = 0
        self.mem: dict[str, Any] = {}
        self._init(keep_retain=False)

    def _init(self, keep_retain: bool) -> None:
        old = self.mem
        self.mem = {}
        for key, v in self.pou.variables.items():
            if v.kind == "VAR_IN_OUT":
                continue
            if keep_retain and v.qualifier == "RETAIN":
                self.mem[key] = old[key]
            elif v.init is not None:
                self.mem[key] = Runner(self, {}).eval(v.init)
            else:
                self.mem[key] = _default(self.prog, v.type)

    def restart(self) -> None:
        """A warm restart (power cycle): every variable to its initial value except VAR RETAIN."""
        self._init(keep_retain=True)

    def bind(self, name: str, target: list[Any]) -> None:
        decl = self.pou.variables[name.upper()]
        if decl.kind != "VAR_IN_OUT":
            raise StError(f"{name} is not VAR_IN_OUT")
        self.refs[name.upper()] = target

    def set(self, name: str, value: Any) -> None:
        if self.pou.variables[name.upper()].kind != "VAR_INPUT":
            raise StError(f"{name} is not an input")
        self.mem[name.upper()] = value

    def get(self, name: str) -> Any:
        return copy.deepcopy(self.mem[name.upper()])

    def scan(self, now_ms: int) -> None:
        for key, v in self.pou.variables.items():
            if v.kind == "VAR_IN_OUT" and key not in self.refs:
                raise StError(f"{v.name} is not bound")
        self.now_ms = now_ms
        Runner(self, {}).stmts(self.pou.body)


class _Return(Exception):
    pass


class Runner:
    """Executes statements against one frame (an FB's memory, or a function call's locals)."""

    def __init__(self, inst: FbInstance, local: dict[str, Any], pou: Pou | None = None) -> None:
        self.inst = inst
        self.pou = pou or inst.pou
        self.local = local  # a FUNCTION's variables; empty for the FB

    def frame(self, key: str) -> dict[str, Any] | list[Any]:
        if self.local:
            return self.local
        decl = self.pou.variables.get(key)
        if decl is not None and decl.kind == "VAR_IN_OUT":
            return self.inst.refs
        return self.inst.mem

    def decl_type(self, key: str) -> Any:
        if self.pou.kind == "FUNCTION" and key == self.pou.name.upper():
            return self.pou.result
        return self.pou.variables[key].type

    def locate(self, node: Tree) -> tuple[Any, Any, Any]:
        """(container, key, type) of an lvalue."""
        key = str(node.children[0]).upper()
        container: Any = self.frame(key)
        t = self.decl_type(key)
        for sel in node.children[1:]:
            container = container[key]
            if sel.data == "index":
                i = self.eval(sel.children[0])
                if not t.low <= i <= t.high:
                    raise StError(f"line {node.meta.line}: index {i} outside {t.low}..{t.high}")
                key, t = i - t.low, t.element
            else:
                key = str(sel.children[0]).upper()
                t = self.inst.prog.structs[t][key] if t in self.inst.prog.structs else STD_FBS[t][key]
        return container, key, t

    def stmts(self, node: Tree) -> None:
        for st in node.children:
            getattr(self, f"st_{st.data}")(st)

    def st_assign(self, node: Tree) -> None:
        container, key, t = self.locate(node.children[0])
        value = self.eval(node.children[1])
        if t in INT_RANGES or t in BIT_WIDTHS:
            value = _fit(t, int(value), node.meta.line)
        elif t == "REAL":
            value = float(value)
        container[key] = value

    def st_if_stmt(self, node: Tree) -> None:
        ch = node.children
        if self.eval(ch[0]):
            self.stmts(ch[1])
            return
        for part in ch[2:]:
            if part is None:
                continue
            if part.data == "elsif":
                if self.eval(part.children[0]):
                    self.stmts(part.children[1])
                    return
            else:
                self.stmts(part)
                return

    def st_for_stmt(self, node: Tree) -> None:
        var, start, stop, step, body = node.children
        key = str(var).upper()
        frame: Any = self.frame(key)
        inc = 1 if step is None else self.eval(step)
        frame[key] = self.eval(start)
        end = self.eval(stop)
        while (inc > 0 and frame[key] <= end) or (inc < 0 and frame[key] >= end):
            self.stmts(body)
            frame[key] += inc

    def st_call_stmt(self, node: Tree) -> None:
        key = str(node.children[0]).upper()
        fb = self.frame(key)[key]  # type: ignore[call-overload]
        fb_type = self.decl_type(key)
        for p in node.children[1:]:
            if p is not None:
                fb[str(p.children[0]).upper()] = self.eval(p.children[1])
        if fb_type == "TON":
            if not fb["IN"]:
                fb["_start"], fb["Q"], fb["ET"] = None, False, 0
            else:
                if fb["_start"] is None:
                    fb["_start"] = self.inst.now_ms
                fb["ET"] = min(self.inst.now_ms - fb["_start"], fb["PT"])
                fb["Q"] = fb["ET"] >= fb["PT"]
        elif fb_type == "R_TRIG":
            fb["Q"] = fb["CLK"] and not fb["_mem"]
            fb["_mem"] = fb["CLK"]
        else:
            raise StError(f"line {node.meta.line}: calls of {fb_type} instances are not interpreted")

    def eval(self, node: Any) -> Any:
        return self.typed(node)[1]

    def typed(self, node: Any) -> tuple[Any, Any]:
        """(static type, value) of an expression."""
        kind = node.data
        line = node.meta.line if not node.meta.empty else 0
        if kind == "int_lit":
            return LIT_INT, int(node.children[0])
        if kind == "based_lit":
            base, digits = str(node.children[0]).split("#")
            return LIT_INT, int(digits.replace("_", ""), int(base))
        if kind == "real_lit":
            return LIT_REAL, float(node.children[0])
        if kind == "time_lit":
            ms = 0
            for num, unit in re.findall(r"(\d+)(MS|S|M|H)", str(node.children[0]).upper()):
                ms += int(num) * {"MS": 1, "S": 1000, "M": 60_000, "H": 3_600_000}[unit]
            return "TIME", ms
        if kind == "true_lit":
            return "BOOL", True
        if kind == "false_lit":
            return "BOOL", False
        if kind == "lvalue":
            container, key, t = self.locate(node)
            return t, container[key]
        if kind == "func_call":
            return self.call(node)
        if kind == "not_":
            t, v = self.typed(node.children[0])
            return (t, not v) if t == "BOOL" else (t, ~v & ((1 << BIT_WIDTHS[t]) - 1))
        if kind == "neg":
            t, v = self.typed(node.children[0])
            return t, (_fit(t, -v, line) if t in INT_RANGES else -v)
        if kind in ("or_", "xor_", "and_"):
            (ta, a), (tb, b) = (self.typed(c) for c in node.children)
            t = _unify(ta, tb, line, kind)
            if t == "BOOL":
                return t, {"or_": a or b, "xor_": a != b, "and_": a and b}[kind]
            return t, {"or_": a | b, "xor_": a ^ b, "and_": a & b}[kind]
        if kind == "compare":
            a, op, b = node.children
            va, vb = self.eval(a), self.eval(b)
            ops: dict[str, Callable[[Any, Any], bool]] = {
                "=": lambda x, y: x == y,
                "<>": lambda x, y: x != y,
                "<": lambda x, y: x < y,
                ">": lambda x, y: x > y,
                "<=": lambda x, y: x <= y,
                ">=": lambda x, y: x >= y,
            }
            return "BOOL", ops[str(op)](va, vb)
        if kind == "arith":
            a, op, b = node.children
            (ta, va), (tb, vb) = self.typed(a), self.typed(b)
            t = _unify(ta, tb, line, str(op))
            o = str(op).upper()
            if o == "/":
                if vb == 0:
                    raise StError(f"line {line}: division by zero")
                v = va / vb if t in ("REAL", LIT_REAL) else int(va / vb)
            elif o == "MOD":
                v = va - int(va / vb) * vb
            else:
                v = {"+": va + vb, "-": va - vb, "*": va * vb}[o]
            return t, (_fit(t, v, line) if t in INT_RANGES else v)
        raise StError(f"line {line}: cannot evaluate {kind}")

    def call(self, node: Tree) -> tuple[Any, Any]:
        head = node.children[0]
        name = str(head).upper()
        args = [self.typed(a) for a in node.children[1:] if a is not None]
        m = _CONV.match(name)
        if m and m.group(1) in ELEMENTARY and m.group(2) in ELEMENTARY:
            return m.group(2), _convert(m.group(1), m.group(2), args[0][1], head.line or 0)
        if name in ("SHL", "SHR"):
            (t, v), (_, n) = args
            mask = (1 << BIT_WIDTHS[t]) - 1
            return t, ((v << n) & mask) if name == "SHL" else (v >> n)
        fn = self.inst.prog.pous[name]
        local: dict[str, Any] = {name: _default(self.inst.prog, fn.result)}
        for key, v in fn.variables.items():
            local[key] = _default(self.inst.prog, v.type)
        for (_, value), pname in zip(args, fn.inputs, strict=True):
            local[pname] = value
        Runner(self.inst, local, fn).stmts(fn.body)
        return fn.result, local[name]
