"""Syntax diagnostics: every entry of the table of known bad inputs, the general rules, odd input,
rendering and JSON, and a property test that no mutated script escapes as another exception."""

from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dmdl.errors import DmdlError, ScriptError
from dmdl.parser import SYNTAX_EXAMPLES, Diagnostic, ScriptErrors, parse
from dmdl.parser.ast import Span


def error_of(text: str | bytes) -> Diagnostic:
    with pytest.raises(ScriptErrors) as info:
        parse(text, "t.chor")
    return info.value.first


def line_col(text: str, offset: int) -> tuple[int, int]:
    """Line and column (from 1) of a 0-based offset, counted here independently of the parser."""
    before = text[:offset]
    return before.count("\n") + 1, offset - (before.rfind("\n") + 1) + 1


def end_of_content(text: str) -> tuple[int, int]:
    """Where "the end of the file" is reported: just after the last non-blank character."""
    return line_col(text, len(text.rstrip()))


# Where each example's diagnostic must stand: the text of the token it points at (its last
# occurrence in the example, or its first with a leading "^"), or "$END" for the end of input.
EXPECTED_AT: dict[str, list[str]] = {
    "hold-arrow": ["->"],
    "missing-with": ["lqr", "swingup", "circling", "dumbbell"],
    "missing-arrow": ["up", "to"],
    "missing-controller": ["for", "until", "$END"],
    "unknown-atom-kind": ["down", "with"],
    "turn-missing-at": ["down", "down"],
    "compare-equals": ["=", "="],
    "for-without-duration": ["for", "for", "for"],
    "until-without-trigger": ["until", "until", "until"],
    "two-durations": ["for", "for"],
    "two-untils": ["until", "until"],
    "trailing-comma": [",", ",", ",", ","],
    "empty-run": ["run", "run", "run"],
    "missing-comma": ["b", "b", "b"],
    "missing-comma-parameters": ["R"],
    "missing-equals": ["{", "hold", "circling", "a"],
    "bare-atom": ["hold", "move", "hold"],
    "misplaced-plant-clause": ["rate", "start", "input"],
    "input-bound": ["u", "<", "=", "20"],
    "start-at": ["down", "{"],
    "rate-empty": ["rate", "rate"],
    "repeat-count": ["(", "n"],
    "crossing-direction": ["up", "increasing"],
    "near-within": ["0.1", "<"],
    "roa-call": ["balance", "balance"],
    "python-power": ["*"],
    "python-or": ["^|"],
}


def test_every_table_entry_has_expected_locations() -> None:
    assert {e.code for e in SYNTAX_EXAMPLES} == set(EXPECTED_AT)
    for e in SYNTAX_EXAMPLES:
        assert len(EXPECTED_AT[e.code]) == len(e.examples), e.code


CASES = [(e, i, ex) for e in SYNTAX_EXAMPLES for i, ex in enumerate(e.examples)]


@pytest.mark.parametrize(("entry", "i", "example"), CASES, ids=[f"{e.code}-{i}" for e, i, _ in CASES])
def test_table_entry(entry, i: int, example: str) -> None:  # type: ignore[no-untyped-def]
    d = error_of(example)
    assert d.code == entry.code
    assert d.message.startswith(entry.message)
    assert d.hint
    where = EXPECTED_AT[entry.code][i]
    if where == "$END":
        expected = end_of_content(example)
    elif where.startswith("^"):
        expected = line_col(example, example.index(where[1:]))
    else:
        expected = line_col(example, example.rindex(where))
    assert (d.span.line, d.span.column) == expected
    assert d.span.file == "t.chor"


def test_table_entries_also_match_in_longer_scripts() -> None:
    # the same mistake after other declarations and on a later line
    text = "plant p\npoint down = {theta2: pi}\natom b = hold down with c\natom a = hold down lqr\n"
    d = error_of(text)
    assert d.code == "missing-with" and (d.span.line, d.span.column) == (4, 20)


# ---------------------------------------------------------------- general rules


def test_unclosed_bracket_points_at_the_opener() -> None:
    text = "plant p\npoint p = {theta2: pi\npoint q = {}"
    d = error_of(text)
    assert d.code == "unclosed-bracket" and "`{`" in d.message
    assert (d.span.line, d.span.column) == (3, 1)
    (rel_span, note), = d.related
    assert (rel_span.line, rel_span.column) == (2, 11) and "opened here" in note


def test_unclosed_paren_at_end_of_file() -> None:
    text = "plant p\natom a = hold p with lqr(Q = diag(1, 2)"
    d = error_of(text)
    assert d.code == "unclosed-bracket" and (d.span.line, d.span.column) == end_of_content(text)
    assert d.related[0][0].column == text.splitlines()[1].index("(") + 1


def test_unmatched_closer() -> None:
    d = error_of("plant p\npoint q = ]")
    assert d.code == "unmatched-bracket" and (d.span.line, d.span.column) == (2, 11)
    d2 = error_of("plant p\npoint q = [1, 2)")
    assert d2.code == "unmatched-bracket" and "`[`" in d2.message


def test_misspelled_keyword_suggests_the_keyword() -> None:
    d = error_of("plant p\natm a = hold p with c")
    assert d.code == "misspelled-keyword" and "`atom`" in d.message and (d.span.line, d.span.column) == (2, 1)
    d2 = error_of("plant p\npoint q = {}\nchoreogrphy c = a")
    assert d2.code == "misspelled-keyword" and "`choreography`" in d2.message


def test_unknown_unit_after_a_number() -> None:
    d = error_of("plant p\natom a = hold p with c for 2 sec")
    assert d.code == "unknown-unit" and "`sec`" in d.message and d.hint and "`s`" in d.hint
    assert (d.span.line, d.span.column) == (2, 30)


def test_equals_in_a_deeper_comparison() -> None:
    d = error_of("plant p\natom a = hold p with c until (after 1 s or (theta2 + 1) = 0)")
    assert d.code == "compare-equals"


def test_unknown_declaration_word() -> None:
    d = error_of("plant p\npoint q = {}\nfoo bar")
    assert d.code == "unknown-declaration" and (d.span.line, d.span.column) == (3, 1)


# ---------------------------------------------------------------- structure (after the parse)


def test_empty_file_and_comment_only_file() -> None:
    for text in ("", "   \n# nothing here\n"):
        d = error_of(text)
        assert d.code == "no-plant" and "empty script" in d.message and (d.span.line, d.span.column) == (1, 1)


def test_missing_plant_reported_at_the_first_declaration() -> None:
    d = error_of("\n\npoint q = {}\nrun a")
    assert d.code == "no-plant" and (d.span.line, d.span.column) == (3, 1)


def test_second_plant_and_second_run_have_related_notes() -> None:
    with pytest.raises(ScriptErrors) as info:
        parse("plant p\nrun a\nplant q\nrun b", "t.chor")
    codes = [d.code for d in info.value.diagnostics]
    assert codes == ["second-plant", "second-run"]  # every problem, in source order
    plant2, run2 = info.value.diagnostics
    assert plant2.related[0][0].line == 1 and run2.related[0][0].line == 2


def test_positional_and_duplicate_parameters_and_duplicate_rate() -> None:
    with pytest.raises(ScriptErrors) as info:
        parse("plant p rate 1 Hz rate 2 Hz\natom a = hold p with lqr(1, R = 2, R = 3)", "t.chor")
    codes = sorted(d.code for d in info.value.diagnostics)
    assert codes == ["duplicate-parameter", "duplicate-rate", "positional-parameter"]


def test_unknown_atom_kind_and_affine_parameters() -> None:
    d = error_of("plant p\natom a = hld(u = 1)")
    assert d.code == "unknown-atom-kind" and d.hint == "did you mean `hold`?"
    with pytest.raises(ScriptErrors) as info:
        parse("plant p\natom a = affine(u = [1], k = 2, y = (1, 2))")
    assert [x.code for x in info.value.diagnostics] == ["unknown-parameter", "bad-output-map"]


# ---------------------------------------------------------------- odd input


@pytest.mark.parametrize(("char", "hint"), [("θ", "theta"), ("π", "pi"), ("°", "deg"), (";", ","), ("\u00a0", "space")])
def test_odd_characters(char: str, hint: str) -> None:
    text = f"plant p\npoint q = {{x: 1 {char} 2}}"
    d = error_of(text)
    assert d.code == "unexpected-character" and d.hint and hint in d.hint
    assert (d.span.line, d.span.column) == (2, text.splitlines()[1].index(char) + 1)


def test_non_ascii_identifier_is_an_error_not_a_crash() -> None:
    d = error_of("plant p\npoint höhe = {}")
    assert d.code == "unexpected-character" and "U+00F6" in d.message


def test_binary_input() -> None:
    d = error_of("plant p\n\x00\x01")
    assert d.code == "binary-file" and (d.span.line, d.span.column) == (2, 1)
    d2 = error_of(b"plant p\npoint q = {}\n\xff\xfe garbage")
    assert d2.code == "not-utf8" and (d2.span.line, d2.span.column) == (3, 1)
    d3 = error_of(b"\x00\x00\xffELF")
    assert d3.code == "binary-file"


def test_control_character() -> None:
    d = error_of("plant p\x07")
    assert d.code == "unexpected-character" and "control" in d.message


@pytest.mark.parametrize("body", [
    "point q = {x: " + "-" * 5000 + "1}",
    "point q = {x: " + "1 + " * 5000 + "1}",
    "run " + "repeat 1 (" * 2000 + "a" + ")" * 2000,
    "atom a = hold p with c until " + "not " * 5000 + "after 1 s",
    "point q = " + "[" * 3000 + "1" + "]" * 3000,
], ids=["unary", "sum", "repeat", "not", "vector"])
def test_deep_nesting_is_reported(body: str) -> None:
    d = error_of("plant p\n" + body)
    assert d.code == "too-deep" and d.span.line == 2


def test_deep_parentheses_alone_are_fine() -> None:
    s = parse("plant p\npoint q = {x: " + "(" * 3000 + "1" + ")" * 3000 + "}")
    assert s.points[0].name.id == "q"


# ---------------------------------------------------------------- rendering


def test_rendering_format() -> None:
    with pytest.raises(ScriptErrors) as info:
        parse("plant p\natom a = hold down lqr\n", "swing.chor")
    text = str(info.value)
    assert text.splitlines() == [
        "swing.chor:2:20: error[missing-with]: expected `with` and a controller after the atom's point (got `lqr`)",
        " 2 | atom a = hold down lqr",
        "   |                    ^^^",
        "hint: an atom names its controller after `with`: `hold down with lqr(Q = diag(1, 1, 10, 1))`",
    ]
    err = info.value
    assert isinstance(err, ScriptError) and isinstance(err, DmdlError) and isinstance(err, ValueError)


def test_related_notes_render_with_their_source_line() -> None:
    with pytest.raises(ScriptErrors) as info:
        parse("plant p\nrun a\nrun b", "x.chor")
    lines = str(info.value).splitlines()
    assert "x.chor:2:1: note: first run line here" in lines
    assert " 2 | run a" in lines


def test_json_form() -> None:
    with pytest.raises(ScriptErrors) as info:
        parse("plant p\nrun a\nrun b", "x.chor")
    (d,) = info.value.to_json()
    assert {"file", "line", "column", "end_line", "end_column", "code", "message", "hint"} <= set(d)
    assert (d["file"], d["line"], d["column"], d["end_line"], d["end_column"]) == ("x.chor", 3, 1, 3, 6)
    assert d["related"][0]["line"] == 2
    json.dumps(d)


def test_script_errors_pickle_and_with_source() -> None:
    import pickle

    with pytest.raises(ScriptErrors) as info:
        parse("plant p\nrun", "x.chor")
    again = pickle.loads(pickle.dumps(info.value))
    assert again.diagnostics == info.value.diagnostics
    bare = ScriptErrors(info.value.diagnostics)
    assert " 2 | run" not in str(bare) and " 2 | run" in str(bare.with_source("plant p\nrun"))


# ---------------------------------------------------------------- never another exception

VALID = """\
plant rotary_pendulum(L1 = 0.452)
  input |u| <= 20 rad/s^2
  rate 60 Hz
  start at {theta2: pi - 0.05}
point down = {theta2: pi}
point up = {theta2: 0}
orbit spin = circling(gamma = 2) around up
atom settle = hold down with lqr(Q = diag(1, 1, 10, 1)) for 2 s
atom pump = move down -> up with swingup(h = 80 ms) until in roa(balance) or after 30 s
atom balance = hold up with lqr(Q = [[1, 0], [0, 1]], R = 1) until not (abs(u) < 1 and theta2 crosses pi upward)
atom t = turn 2 times at down with dumbbell(w = 20)
atom f = affine(u = [1], K = [[0, 0]], d = [0, 0], y = (theta1, theta2)) for 1 s
choreography show = pump, balance for 3 s
run settle, repeat 2 (show, settle), (balance for 10 s)
"""
TOKENS = VALID.replace("\n", " \n ").split(" ")
LINES = VALID.splitlines(keepends=True)


@st.composite
def mutated(draw: st.DrawFn) -> str | bytes:
    kind = draw(st.sampled_from(["del-tok", "dup-tok", "swap-tok", "del-line", "dup-line", "swap-line", "bytes", "insert"]))
    toks, lines = list(TOKENS), list(LINES)
    if kind.endswith("tok"):
        i = draw(st.integers(0, len(toks) - 1))
        j = draw(st.integers(0, len(toks) - 1))
        if kind == "del-tok":
            del toks[i]
        elif kind == "dup-tok":
            toks.insert(i, toks[i])
        else:
            toks[i], toks[j] = toks[j], toks[i]
        return " ".join(toks)
    if kind.endswith("line"):
        i = draw(st.integers(0, len(lines) - 1))
        j = draw(st.integers(0, len(lines) - 1))
        if kind == "del-line":
            del lines[i]
        elif kind == "dup-line":
            lines.insert(i, lines[i])
        else:
            lines[i], lines[j] = lines[j], lines[i]
        return "".join(lines)
    data = VALID.encode()
    at = draw(st.integers(0, len(data)))
    if kind == "bytes":
        return data[:at] + draw(st.binary(min_size=1, max_size=4)) + data[at:]
    text = VALID[:at] + draw(st.text(min_size=1, max_size=3)) + VALID[at:]
    return text


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_mutated_scripts_parse_or_raise_located_diagnostics(text: str | bytes) -> None:
    try:
        parse(text, "m.chor")
    except ScriptErrors as err:
        assert err.diagnostics
        for d in err.diagnostics:
            assert isinstance(d.span, Span) and d.span.line >= 1 and d.span.column >= 1
            assert d.span.end_pos >= d.span.start_pos
        str(err)
        json.dumps(err.to_json())
