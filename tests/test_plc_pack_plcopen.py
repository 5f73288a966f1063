"""The pack's PLCopen XML project (``gangue_mailbox.xml``): the same types, POUs, variables and statements as
the Structured Text, checked against what ``st_subset`` reads from the .st file (an independent parser),
in the TC6 v2.01 element order an importing tool expects."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Any

import pytest
from st_subset import ArrayType, load

from drivers.plc.pack import PLCOPEN_FILE, ST_FILE, PackSources, build_pack, load_sources
from drivers.plc.plcopen import TC6_NS, XHTML_NS, PlcOpenError, plcopen_xml

NS = {"tc6": TC6_NS, "xhtml": XHTML_NS}
SECTION_KINDS = {"inputVars": "VAR_INPUT", "outputVars": "VAR_OUTPUT", "inOutVars": "VAR_IN_OUT", "localVars": "VAR"}


@pytest.fixture(scope="module")
def pack() -> dict[str, str]:
    sources: PackSources = load_sources()
    return build_pack(sources)


@pytest.fixture(scope="module")
def project(pack: dict[str, str]) -> ET.Element:
    return ET.fromstring(pack[PLCOPEN_FILE])


def _type_of(type_el: ET.Element) -> Any:
    """The st_subset form of a TC6 type element: an upper-case name or an ArrayType."""
    (el,) = list(type_el)
    tag = el.tag.removeprefix(f"{{{TC6_NS}}}")
    if tag == "array":
        dim = el.find("tc6:dimension", NS)
        base = el.find("tc6:baseType", NS)
        assert dim is not None and base is not None
        element = _type_of(base)
        assert isinstance(element, str)
        return ArrayType(int(dim.get("lower", "")), int(dim.get("upper", "")), element)
    if tag == "derived":
        return el.get("name", "").upper()
    return tag.upper()


def _children(el: ET.Element) -> list[str]:
    return [c.tag.removeprefix(f"{{{TC6_NS}}}") for c in el]


def test_the_project_holds_every_struct_and_pou_of_the_st(pack: dict[str, str], project: ET.Element) -> None:
    st = load(pack[ST_FILE])
    assert project.tag == f"{{{TC6_NS}}}project"
    assert _children(project) == ["fileHeader", "contentHeader", "types", "instances"]
    header = project.find("tc6:fileHeader", NS)
    assert header is not None and all(header.get(a) for a in ("companyName", "productName", "creationDateTime"))

    structs = {
        dt.get("name", "").upper(): {
            v.get("name", "").upper(): _type_of(v.find("tc6:type", NS))  # type: ignore[arg-type]
            for v in dt.findall("tc6:baseType/tc6:struct/tc6:variable", NS)
        }
        for dt in project.findall("tc6:types/tc6:dataTypes/tc6:dataType", NS)
    }
    assert structs == st.structs

    pous = project.findall("tc6:types/tc6:pous/tc6:pou", NS)
    assert {p.get("name", "").upper() for p in pous} == set(st.pous)
    for el in pous:
        pou = st.pous[el.get("name", "").upper()]
        assert el.get("pouType") == {"FUNCTION": "function", "FUNCTION_BLOCK": "functionBlock"}[pou.kind]
        order = _children(el)
        assert order[:2] == ["interface", "body"] and set(order[2:]) <= {"documentation"}, order
        interface = el.find("tc6:interface", NS)
        assert interface is not None
        ret = interface.find("tc6:returnType", NS)
        assert (_type_of(ret) if ret is not None else None) == pou.result
        seen = {}
        for section in interface:
            tag = section.tag.removeprefix(f"{{{TC6_NS}}}")
            if tag == "returnType":
                continue
            qualifier = "RETAIN" if section.get("retain") == "true" else "CONSTANT" if section.get("constant") else ""
            for v in section.findall("tc6:variable", NS):
                assert _children(v)[0] == "type"
                init = v.find("tc6:initialValue/tc6:simpleValue", NS)
                seen[v.get("name", "").upper()] = (
                    SECTION_KINDS[tag],
                    qualifier,
                    _type_of(v.find("tc6:type", NS)),  # type: ignore[arg-type]
                    init is not None,
                )
        expected = {n: (d.kind, d.qualifier, d.type, d.init is not None) for n, d in pou.variables.items()}
        assert seen == expected, pou.name


def test_each_body_is_the_st_statements_of_its_pou(pack: dict[str, str], project: ET.Element) -> None:
    st_text = pack[ST_FILE]
    for el in project.findall("tc6:types/tc6:pous/tc6:pou", NS):
        name = el.get("name", "")
        kind = {"function": "FUNCTION", "functionBlock": "FUNCTION_BLOCK"}[el.get("pouType", "")]
        # In the .st file: the text after the POU's last END_VAR up to its END_FUNCTION[_BLOCK].
        pou_text = st_text.split(f"{kind} {name}", 1)[1].split(f"END_{kind}\n", 1)[0]
        statements = pou_text.rsplit("END_VAR", 1)[1]
        body = el.find("tc6:body/tc6:ST/xhtml:p", NS)
        assert body is not None and body.text and ":=" in body.text
        assert body.text.split() == statements.split(), name  # the same tokens, line by line dedented


def test_constants_keep_their_values(project: ET.Element, pack: dict[str, str]) -> None:
    values = {
        v.get("name"): v.find("tc6:initialValue/tc6:simpleValue", NS)
        for v in project.findall(".//tc6:localVars[@constant='true']/tc6:variable", NS)
    }
    assert values and all(e is not None for e in values.values())
    for name, el in values.items():
        assert el is not None
        assert f"{name} : " in pack[ST_FILE] and f":= {el.get('value')};" in pack[ST_FILE], name


def test_regenerating_gives_the_same_bytes(pack: dict[str, str]) -> None:
    assert build_pack(load_sources())[PLCOPEN_FILE] == pack[PLCOPEN_FILE]


def test_st_the_writer_does_not_know_is_refused_naming_the_line(pack: dict[str, str]) -> None:
    broken = pack[ST_FILE].replace("END_TYPE", "END_TYPE\nPROGRAM Main\nEND_PROGRAM", 1)
    with pytest.raises(PlcOpenError, match=r"ST line \d+: not a TYPE, FUNCTION or FUNCTION_BLOCK: 'PROGRAM Main'"):
        plcopen_xml(broken, "p", "1", "test")
    unterminated = pack[ST_FILE].replace("END_FUNCTION_BLOCK", "")
    with pytest.raises(PlcOpenError, match="no END_FUNCTION_BLOCK"):
        plcopen_xml(unterminated, "p", "1", "test")
