"""The pack's Structured Text as a PLCopen XML project (IEC 61131-10 / TC6 XML v2.01), for the engineering
tools that import PLCopen XML (CODESYS, TwinCAT, Beremiz, B&R Automation Studio, ...) rather than .st files.

It is written from the generated ST (``pack.structured_text``), never by hand: the declarations become
the TC6 ``types`` (one ``struct`` per STRUCT) and each POU's ``interface`` (``inputVars``, ``outputVars``,
``inOutVars``, ``localVars`` with ``retain`` / ``constant``), each declaration's comment its
``documentation``, and the statements the POU's ``ST`` body as they stand in the .st file. The reader
here knows only the layout ``pack.py`` writes (one declaration per line); anything else is a
``PlcOpenError`` naming the line, so a change to the ST writer cannot give a silently incomplete project.

``creationDateTime`` is the Unix epoch: regenerating the pack gives the same bytes, as for the .st file.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

from appliance.base.errors import GangueError

TC6_NS = "http://www.plcopen.org/xml/tc6_0201"
XHTML_NS = "http://www.w3.org/1999/xhtml"
CREATION = "1970-01-01T00:00:00"  # the reproducible-build epoch: the same map gives the same file
# IEC 61131-3 elementary types: a TC6 element of the same name; any other type name is a derived type.
ELEMENTARY = frozenset(
    {"BOOL", "BYTE", "WORD", "DWORD", "LWORD", "SINT", "INT", "DINT", "LINT", "USINT", "UINT", "UDINT", "ULINT"}
    | {"REAL", "LREAL", "TIME", "DATE", "DT", "TOD"}
)
SECTIONS = {"VAR_INPUT": "inputVars", "VAR_OUTPUT": "outputVars", "VAR_IN_OUT": "inOutVars", "VAR": "localVars"}
POU_TYPES = {"FUNCTION": "function", "FUNCTION_BLOCK": "functionBlock"}

_DECL = re.compile(r"^\s*(\w+)\s*:\s*(.+?)(?:\s*:=\s*(.+?))?\s*;\s*(?:\(\*\s*(.*?)\s*\*\))?\s*$")
_ARRAY = re.compile(r"^ARRAY\[\s*(-?\d+)\s*\.\.\s*(-?\d+)\s*\]\s+OF\s+(\w+)$")
_VAR_OPEN = re.compile(r"^\s*(VAR_INPUT|VAR_OUTPUT|VAR_IN_OUT|VAR)(?:\s+(RETAIN|CONSTANT))?\s*$")
_POU_OPEN = re.compile(r"^(FUNCTION_BLOCK|FUNCTION)\s+(\w+)(?:\s*:\s*(\w+))?\s*$")


class PlcOpenError(GangueError):
    """The ST holds a line the PLCopen writer does not know."""


@dataclass(frozen=True)
class Declaration:
    name: str
    type: str  # as written: BOOL, GangueGraspTarget, ARRAY[0..3] OF UINT
    init: str | None
    comment: str


@dataclass
class VarSection:
    kind: str  # VAR_INPUT, VAR_OUTPUT, VAR_IN_OUT, VAR
    qualifier: str  # "", RETAIN, CONSTANT
    variables: list[Declaration] = field(default_factory=list)


@dataclass
class PouText:
    name: str
    kind: str  # FUNCTION, FUNCTION_BLOCK
    result: str | None
    comment: str
    sections: list[VarSection]
    body: str


@dataclass
class StDocument:
    comment: str  # the file's opening comment
    structs: dict[str, list[Declaration]]
    pous: list[PouText]


def read_st(text: str) -> StDocument:
    """The declarations and bodies of the ST ``pack.py`` writes."""
    lines = text.splitlines()
    doc = StDocument("", {}, [])
    i = 0

    def fail(n: int, why: str) -> PlcOpenError:
        return PlcOpenError(f"ST line {n + 1}: {why}: {lines[n].strip()!r}")

    def comment_at(n: int) -> tuple[str, int]:
        """The (* ... *) comment starting at line n and the line after it."""
        start = n
        while "*)" not in lines[n]:
            n += 1
            if n >= len(lines):
                raise fail(start, "comment not closed")
        block = "\n".join(line.strip() for line in lines[start : n + 1])
        return block.removeprefix("(*").removesuffix("*)").strip(), n + 1

    def declaration(n: int) -> Declaration:
        m = _DECL.match(lines[n])
        if m is None:
            raise fail(n, "not a declaration")
        name, st_type, init, note = m.groups()
        return Declaration(name, st_type.strip(), init, note or "")

    while i < len(lines):
        line = lines[i].strip()
        if not line:
            i += 1
        elif line.startswith("(*"):
            note, i = comment_at(i)
            doc.comment = doc.comment or note
        elif line == "TYPE":
            i += 1
            while lines[i].strip() != "END_TYPE":
                name = lines[i].strip().removesuffix(":").strip()
                if not re.fullmatch(r"\w+", name) or lines[i + 1].strip() != "STRUCT":
                    raise fail(i, "expected 'NAME :' then STRUCT")
                i += 2
                fields = []
                while lines[i].strip() != "END_STRUCT;":
                    fields.append(declaration(i))
                    i += 1
                doc.structs[name] = fields
                i += 1
            i += 1
        elif m := _POU_OPEN.match(line):
            kind, name, result = m.groups()
            if (kind == "FUNCTION") != (result is not None):
                raise fail(i, "a FUNCTION has a result type, a FUNCTION_BLOCK none")
            i += 1
            note = ""
            if lines[i].strip().startswith("(*"):
                note, i = comment_at(i)
            sections: list[VarSection] = []
            while (v := _VAR_OPEN.match(lines[i])) is not None:
                section = VarSection(v.group(1), v.group(2) or "")
                i += 1
                while lines[i].strip() != "END_VAR":
                    section.variables.append(declaration(i))
                    i += 1
                sections.append(section)
                i += 1
            end = f"END_{kind}"
            start = i
            while lines[i].strip() != end:
                i += 1
                if i >= len(lines):
                    raise fail(start, f"no {end}")
            body = "\n".join(lines[start:i]).strip("\n")
            doc.pous.append(PouText(name, kind, result, note, sections, _dedent(body)))
            i += 1
        else:
            raise fail(i, "not a TYPE, FUNCTION or FUNCTION_BLOCK")
    return doc


def _dedent(body: str) -> str:
    lines = body.splitlines()
    indent = min((len(s) - len(s.lstrip()) for s in lines if s.strip()), default=0)
    return "\n".join(s[indent:] for s in lines)


def plcopen_xml(st_text: str, project: str, version: str, product_version: str) -> str:
    """The PLCopen XML project of ``st_text`` (the pack's ST), named ``project`` at content ``version``."""
    doc = read_st(st_text)
    ET.register_namespace("", TC6_NS)
    ET.register_namespace("xhtml", XHTML_NS)
    root = ET.Element(_q("project"))
    ET.SubElement(
        root,
        _q("fileHeader"),
        companyName="gangue appliance",
        productName="gangue plc pack",
        productVersion=product_version,
        creationDateTime=CREATION,
    )
    content = ET.SubElement(root, _q("contentHeader"), name=project, version=version)
    if doc.comment:
        ET.SubElement(content, _q("Comment")).text = doc.comment
    coords = ET.SubElement(content, _q("coordinateInfo"))
    for language in ("fbd", "ld", "sfc"):  # required by the schema, unused by ST
        ET.SubElement(ET.SubElement(coords, _q(language)), _q("scaling"), x="1", y="1")
    types = ET.SubElement(root, _q("types"))
    data_types = ET.SubElement(types, _q("dataTypes"))
    for name, fields in doc.structs.items():
        dt = ET.SubElement(data_types, _q("dataType"), name=name)
        struct = ET.SubElement(ET.SubElement(dt, _q("baseType")), _q("struct"))
        for f in fields:
            _variable(struct, f)
    pous = ET.SubElement(types, _q("pous"))
    for pou in doc.pous:
        el = ET.SubElement(pous, _q("pou"), name=pou.name, pouType=POU_TYPES[pou.kind])
        interface = ET.SubElement(el, _q("interface"))
        if pou.result is not None:
            _type(ET.SubElement(interface, _q("returnType")), pou.result)
        for section in pou.sections:
            attrs = {section.qualifier.lower(): "true"} if section.qualifier else {}
            var_list = ET.SubElement(interface, _q(SECTIONS[section.kind]), attrs)
            for d in section.variables:
                _variable(var_list, d)
        body = ET.SubElement(ET.SubElement(el, _q("body")), _q("ST"))
        ET.SubElement(body, f"{{{XHTML_NS}}}p").text = pou.body
        if pou.comment:
            _documentation(el, pou.comment)
    instances = ET.SubElement(root, _q("instances"))
    ET.SubElement(instances, _q("configurations"))
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _q(tag: str) -> str:
    return f"{{{TC6_NS}}}{tag}"


def _variable(parent: ET.Element, d: Declaration) -> None:
    var = ET.SubElement(parent, _q("variable"), name=d.name)
    _type(ET.SubElement(var, _q("type")), d.type)
    if d.init is not None:
        ET.SubElement(ET.SubElement(var, _q("initialValue")), _q("simpleValue"), value=d.init)
    if d.comment:
        _documentation(var, d.comment)


def _documentation(parent: ET.Element, text: str) -> None:
    ET.SubElement(ET.SubElement(parent, _q("documentation")), f"{{{XHTML_NS}}}p").text = text


def _type(parent: ET.Element, st_type: str) -> None:
    """A TC6 ``dataType`` for the ST type: an elementary element, an array, or a derived type by name."""
    if m := _ARRAY.match(st_type):
        low, high, element = m.groups()
        array = ET.SubElement(parent, _q("array"))
        ET.SubElement(array, _q("dimension"), lower=low, upper=high)
        _type(ET.SubElement(array, _q("baseType")), element)
    elif st_type.upper() in ELEMENTARY:
        ET.SubElement(parent, _q(st_type.upper()))
    elif re.fullmatch(r"\w+", st_type):
        ET.SubElement(parent, _q("derived"), name=st_type)
    else:
        raise PlcOpenError(f"ST type {st_type!r}: not an elementary, array or named type")
