"""Config files: the shipped ones load, and every kind of mistake names file, line and key.

An operator fixing a config on a vehicle only sees these lines, so the tests
pin the file:line prefix and the dotted key of each message, not just that
loading fails.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from appliance import cli, pallet_types
from appliance.config import (
    ConfigError,
    default_settings,
    dump_toml,
    key_lines,
    load_config,
    parse_config,
    resolve_pallet_type,
    running_settings,
    settings_to_dict,
)
from appliance.estimator import slicing
from appliance.settings import CustomPalletSettings, Settings

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = [ROOT / "configs" / "palletd.toml", ROOT / "configs" / "demo.toml"]

GOOD_CUSTOM = """\
[pallet]
type = "cpx"

[pallet.custom.cpx]
face_width_mm = 1000
height_mm = 138
length_mm = 1200
block_x_mm = [[0, 100], [450, 550], [900, 1000]]
pocket_height_mm = 98
"""


def errors(text: str, filename: str = "x.toml") -> list[str]:
    """The lines a bad config gives, one per problem."""
    with pytest.raises(ConfigError) as info:
        parse_config(textwrap.dedent(text), filename)
    lines = str(info.value).splitlines()
    assert len(lines) == len(info.value.problems)
    return lines


def one_error(text: str) -> str:
    lines = errors(text)
    assert len(lines) == 1, lines
    return lines[0]


# --------------------------------------------------------------------------- good files


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_configs_load(path: Path) -> None:
    settings = load_config(path)
    assert isinstance(settings, Settings)
    assert resolve_pallet_type(settings.pallet).name == settings.pallet.type


def test_production_config_is_a_d415_on_the_vehicle_network() -> None:
    s = load_config(SHIPPED[0])
    assert (s.source.kind, s.source.width, s.source.height, s.source.fps) == ("d415", 848, 480, 30.0)
    assert (s.modbus.enabled, s.modbus.host, s.modbus.port) == (True, "0.0.0.0", 502)
    assert (s.can.enabled, s.can.interface, s.can.channel) == (True, "socketcan", "can0")
    assert s.mount.pitch_deg < 0


def test_demo_config_needs_no_hardware() -> None:
    s = load_config(SHIPPED[1])
    assert s.source.kind == "simulator" and s.source.scenario in ("approach", "floor") and s.source.realtime
    assert (s.modbus.enabled, s.modbus.host, s.modbus.port) == (True, "127.0.0.1", 5020)
    assert (s.can.enabled, s.can.interface) == (True, "virtual")


def test_empty_file_gives_defaults() -> None:
    assert parse_config("", "empty.toml") == default_settings()


def test_values_are_typed_int_becomes_float() -> None:
    s = parse_config("[source]\nfps = 15\n[estimator]\nicp_voxel_mm = 30\n", "x.toml")
    assert s.source.fps == 15.0 and isinstance(s.source.fps, float)
    assert s.estimator.icp_voxel_mm == 30.0 and isinstance(s.estimator.icp_voxel_mm, float)


def test_custom_pallet_type_good() -> None:
    s = parse_config(GOOD_CUSTOM, "x.toml")
    table = s.pallet.custom["cpx"]
    assert isinstance(table, CustomPalletSettings)
    assert table.face_width_mm == 1000.0 and isinstance(table.face_width_mm, float)
    assert table.block_x_mm == [[0.0, 100.0], [450.0, 550.0], [900.0, 1000.0]] and table.pocket_bottom_mm == 0.0
    pallet = resolve_pallet_type(s.pallet)
    assert pallet.name == "cpx" and pallet.face_width_mm == 1000.0
    assert pallet.pocket_width_mm == pytest.approx(350.0)


@pytest.mark.parametrize("text", ["", GOOD_CUSTOM, (ROOT / "configs" / "palletd.toml").read_text()],
                         ids=["defaults", "custom", "production"])
def test_dump_toml_reads_back_to_the_same_settings(text: str) -> None:
    """As the estimator runs them (running_settings: the slice depth fitted to the configured types, so that the
    written depth passes the overlap check)."""
    settings = running_settings(parse_config(text, "x.toml"))
    assert parse_config(dump_toml(settings), "dump.toml") == settings
    assert settings_to_dict(settings)["modbus"]["port"] == settings.modbus.port


# --------------------------------------------------------------------------- each kind of error


def test_unknown_section_names_line_and_suggests() -> None:
    assert one_error("# c\n[modbsu]\nport = 1\n") == "x.toml:2: unknown section 'modbsu' (did you mean 'modbus'?)"


def test_unknown_nested_key_names_line_and_suggests() -> None:
    text = "[modbus]\nenabled = true\nprot = 502\n"
    assert one_error(text) == "x.toml:3: unknown key 'modbus.prot' (did you mean 'port'?)"


def test_unknown_dotted_key_at_top_level() -> None:
    assert one_error("\n\nmodbus.prot = 502\n").startswith("x.toml:3: unknown key 'modbus.prot'")


def test_wrong_type() -> None:
    assert one_error("[mount]\n\nheight_mm = \"abc\"\n") == (
        'x.toml:3: mount.height_mm: expected a number, got string "abc"')


def test_bool_is_not_an_int() -> None:
    assert one_error("[modbus]\nport = true\n") == "x.toml:2: modbus.port: expected an integer, got boolean true"


def test_float_is_not_an_int() -> None:
    assert "modbus.port: expected an integer, got number 502.5" in one_error("[modbus]\nport = 502.5\n")


def test_section_must_be_a_table() -> None:
    assert one_error("modbus = 5\n").startswith("x.toml:1: modbus: expected a table")


def test_out_of_range() -> None:
    text = "[estimator]\nslice_depth_mm = 2000\nslice_step_mm = 1100\n"
    assert one_error(text) == "x.toml:3: estimator.slice_step_mm = 1100: must be <= 1000"
    assert one_error("[modbus]\nport = 0\n") == "x.toml:2: modbus.port = 0: must be >= 1"


def test_not_finite() -> None:
    assert one_error("[source]\nfps = nan\n") == "x.toml:2: source.fps = nan: must be a finite number"


def test_bad_choice_suggests() -> None:
    assert one_error('[target]\nrule = "nearst"\n').startswith(
        "x.toml:2: target.rule = \"nearst\": must be one of 'forward', 'nearest'")
    assert one_error('[target]\nrule = "nearst"\n').endswith("(did you mean 'nearest'?)")


def test_bad_list_element() -> None:
    msg = one_error('[source]\nfilters = ["spatial", "spacial"]\n')
    assert msg.startswith('x.toml:2: source.filters[1] = "spacial": must be one of')
    assert msg.endswith("(did you mean 'spatial'?)")
    assert one_error('[source]\nfilters = ["spatial", 3]\n') == (
        "x.toml:2: source.filters[1]: expected a string, got integer 3")


def test_icp_voxel_size_is_one_positive_number() -> None:
    assert one_error("[estimator]\nicp_voxel_mm = 0\n") == "x.toml:2: estimator.icp_voxel_mm = 0: must be >= 1"
    assert one_error("[estimator]\nicp_voxel_mm = 5000\n") == (
        "x.toml:2: estimator.icp_voxel_mm = 5000: must be <= 500")
    assert one_error("[estimator]\nicp_voxel_mm = [40, 20]\n") == (
        "x.toml:2: estimator.icp_voxel_mm: expected a number, got array [40, 20]")


def test_removed_voxel_schedule_names_its_replacement() -> None:
    # Only the schedule's 40 mm stage (else the one nearest 40 mm) ever ran: the error says what to write.
    text = "[estimator]\nicp_voxel_schedule_mm = [\n  40,\n  20,\n  10,\n]\n"
    assert one_error(text) == (
        "x.toml:2: estimator.icp_voxel_schedule_mm: replaced by icp_voxel_mm (one kiss-icp voxel size, mm); "
        "only the 40 mm stage ever ran: write icp_voxel_mm = 40 or leave it out (the default)")
    assert one_error("[estimator]\nicp_voxel_schedule_mm = [30, 10]\n") == (
        "x.toml:2: estimator.icp_voxel_schedule_mm: replaced by icp_voxel_mm (one kiss-icp voxel size, mm); "
        "of [30, 10] only the stage nearest 40 mm ever ran: write icp_voxel_mm = 30")
    assert one_error("[estimator]\nicp_voxel_schedule_mm = \"fine\"\n") == (
        "x.toml:2: estimator.icp_voxel_schedule_mm: replaced by icp_voxel_mm (one kiss-icp voxel size, mm); "
        "only the 40 mm stage of a schedule ever ran")


def test_min_range_below_max_range() -> None:
    text = "[estimator]\nmin_range_mm = 5000\nmax_range_mm = 4000\n"
    assert one_error(text) == (
        "x.toml:2: estimator.min_range_mm = 5000: must be < estimator.max_range_mm = 4000")


def test_slices_must_overlap() -> None:
    msg = one_error("[estimator]\nslice_depth_mm = 100\nslice_step_mm = 100\n")
    assert msg.startswith("x.toml:2: estimator.slice_depth_mm = 100: must be > estimator.slice_step_mm = 100")


def test_slice_overlap_must_cover_the_yawed_face() -> None:
    # EPAL 800 mm face at 15° spans 800·sin 15° = 207 mm of depth; 300 - 200 = 100 mm overlap is too little.
    msg = one_error("[estimator]\nmax_yaw_deg = 15\nslice_depth_mm = 300\nslice_step_mm = 200\n")
    assert msg.startswith("x.toml:3: estimator.slice_depth_mm - estimator.slice_step_mm = 300 - 200 = 100 mm")
    assert "800·sin(15°) = 207 mm" in msg and "estimator.max_yaw_deg = 15" in msg


def test_slice_overlap_uses_the_selected_pallet() -> None:
    # At the default 25° an EPAL's 800 mm face spans 338 mm of depth and epal-long's 1200 mm face 507 mm: a depth
    # written in the file is refused where its overlap falls short; left at its default (Table A.1's 400 mm), the
    # estimator deepens it (slicing.fitted_depth_mm): 440 mm for epal, 610 mm for epal-long.
    msg = one_error('[pallet]\ntype = "epal-long"\n[estimator]\nslice_depth_mm = 600\n')
    assert msg.startswith("x.toml:4: estimator.slice_depth_mm - estimator.slice_step_mm") and "= 507 mm" in msg
    parse_config('[pallet]\ntype = "epal-long"\n[estimator]\nslice_depth_mm = 620\n', "x.toml")
    s = parse_config('[pallet]\ntype = "epal-long"\n', "x.toml")
    assert s.estimator.slice_depth_mm == 400.0
    assert slicing.fitted_depth_mm(s.estimator, resolve_pallet_type(s.pallet)) == 610.0
    assert slicing.fitted_depth_mm(s.estimator, resolve_pallet_type(parse_config("", "x.toml").pallet)) == 440.0
    # the thesis' 15° fits an EPAL in Table A.1's slices as they are, epal-long in 420 mm ones
    s15 = parse_config('[pallet]\ntype = "epal-long"\n[estimator]\nmax_yaw_deg = 15\n', "x.toml")
    assert slicing.fitted_depth_mm(s15.estimator, resolve_pallet_type(s15.pallet)) == 420.0
    assert slicing.fitted_depth_mm(s15.estimator, pallet_types.epal()) == 400.0
    # the slices follow the yaw the search is sized for (search_yaw_deg, or max_yaw_deg where that is less): a
    # pallet turned beyond it is found by the front view's turned planes, not by deeper slices
    wide = parse_config('[pallet]\ntype = "epal-long"\n[estimator]\nmax_yaw_deg = 45\nsearch_yaw_deg = 15\n', "x.toml")
    assert slicing.fitted_depth_mm(wide.estimator, resolve_pallet_type(wide.pallet)) == 420.0
    assert "estimator.search_yaw_deg = 15" in one_error(
        "[estimator]\nsearch_yaw_deg = 15\nslice_depth_mm = 300\nslice_step_mm = 200\n")


def test_path_required_for_recordings() -> None:
    assert one_error('[source]\nkind = "folder"\n') == (
        'x.toml:2: source.path: required when source.kind = "folder"')
    parse_config('[source]\nkind = "realsense-file"\npath = "a.bag"\n', "x.toml")


def test_unknown_pallet_type() -> None:
    msg = one_error('[pallet]\ntype = "epall"\n')
    assert msg.startswith('x.toml:2: pallet.type = "epall": must be a built-in type') and "'epal'" in msg


def test_custom_pallet_overlapping_blocks_names_the_key() -> None:
    text = GOOD_CUSTOM.replace("[450, 550]", "[50, 550]")
    assert one_error(text) == (
        "x.toml:8: pallet.custom.cpx.block_x_mm: pallet type 'cpx': blocks must have positive width and not overlap")


def test_custom_pallet_geometry_problems_each_name_their_key() -> None:
    text = GOOD_CUSTOM.replace("[450, 550]", "[50, 550]").replace("pocket_height_mm = 98", "pocket_height_mm = 140")
    assert errors(text) == [
        "x.toml:8: pallet.custom.cpx.block_x_mm: pallet type 'cpx': blocks must have positive width and not overlap",
        "x.toml:9: pallet.custom.cpx.pocket_height_mm: pallet type 'cpx': pocket must lie below the deck top "
        "(138.0 mm)",
    ]
    assert one_error(GOOD_CUSTOM.replace("[900, 1000]", "[900, 1100]")) == (
        "x.toml:8: pallet.custom.cpx.block_x_mm: pallet type 'cpx': blocks must lie within the face width 1000.0")


def test_custom_pallet_values_are_checked_like_any_setting() -> None:
    assert one_error(GOOD_CUSTOM.replace("[450, 550]", "[450]")) == (
        "x.toml:8: pallet.custom.cpx.block_x_mm[1] = [450]: expected [left, right] in mm")
    assert one_error(GOOD_CUSTOM.replace("[450, 550]", "[450, nan]")) == (
        "x.toml:8: pallet.custom.cpx.block_x_mm[1][1] = nan: must be a finite number")
    assert one_error(GOOD_CUSTOM + "pocket_bottom_mm = -3\n") == (
        "x.toml:10: pallet.custom.cpx.pocket_bottom_mm = -3: must be >= 0")
    assert one_error(GOOD_CUSTOM.replace("face_width_mm = 1000", "face_width_mm = true")) == (
        "x.toml:5: pallet.custom.cpx.face_width_mm: expected a number, got boolean true")
    assert one_error('[pallet]\ncustom = { a = 3 }\n') == (
        "x.toml:2: pallet.custom.a: expected a table [pallet.custom.a], got integer 3")


def test_custom_pallet_key_errors() -> None:
    text = GOOD_CUSTOM.replace("length_mm = 1200", "lenght_mm = 1200").replace("height_mm = 138", "height_mm = -1")
    assert errors(text) == [
        "x.toml:4: pallet.custom.cpx: missing length_mm",
        "x.toml:6: pallet.custom.cpx.height_mm = -1: must be > 0",
        "x.toml:7: unknown key 'pallet.custom.cpx.lenght_mm' (did you mean 'length_mm'?)",
    ]


def test_custom_pallet_in_inline_table_maps_to_its_line() -> None:
    text = '[pallet]\ntype = "epal"\ncustom = { x = { face_width_mm = "wide" } }\n'
    lines = errors(text)
    assert lines == ['x.toml:3: pallet.custom.x.face_width_mm: expected a number, got string "wide"',
                     "x.toml:3: pallet.custom.x: missing height_mm, length_mm, block_x_mm, pocket_height_mm"]


def test_custom_pallet_may_not_shadow_builtin() -> None:
    assert one_error(GOOD_CUSTOM.replace("cpx", "epal")).startswith(
        "x.toml:4: pallet.custom.epal: a custom type may not reuse the built-in name")


def test_toml_syntax_error_keeps_line() -> None:
    msg = one_error("[source]\nkind = \n")
    assert msg.startswith("x.toml:2: TOML syntax error:") and "line 2" in msg


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value) == f"{path}: config file not found"


def test_all_problems_reported_together_in_file_order() -> None:
    text = """\
        [modbus]
        prot = 502
        port = "abc"

        [source]
        kind = "d41"

        [estimator]
        min_range_mm = 5000
        max_range_mm = 4000
    """
    lines = errors(text)
    assert [line.split(":")[1] for line in lines] == ["2", "3", "6", "9"]
    assert "modbus.prot" in lines[0] and "modbus.port" in lines[1]
    assert "source.kind" in lines[2] and "estimator.min_range_mm" in lines[3]


# --------------------------------------------------------------------------- key -> line index


def test_key_lines_index() -> None:
    text = textwrap.dedent('''\
        top = 1
        [a]
        b.c = 2            # dotted key
        "q.k" = 3
        arr = [
          [1, 2],
          [3, 4],
        ]
        s = """
        x = 1
        """
        [a.sub]
        d = { e = 1 }
        [[arr2]]
        f = 1
    ''')
    index = key_lines(text)
    assert index[("top",)] == 1
    assert index[("a",)] == 2
    assert index[("a", "b", "c")] == 3 and index[("a", "b")] == 3
    assert index[("a", "q.k")] == 4
    assert index[("a", "arr")] == 5
    assert ("a", "x") not in index            # inside a multi-line string
    assert index[("a", "sub", "d")] == 13
    assert index[("arr2", "f")] == 15


# --------------------------------------------------------------------------- palletd check-config


def test_check_config_good(capsys: pytest.CaptureFixture[str]) -> None:
    path = str(SHIPPED[1])
    assert cli.main(["check-config", path]) == 0
    out, err = capsys.readouterr()
    assert out == "" and err.strip() == f"{path}: ok"


def test_check_config_print_shows_effective_settings(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["check-config", str(SHIPPED[1]), "--print"]) == 0
    out, _ = capsys.readouterr()
    assert "[estimator]" in out and "slice_step_mm = 100.0" in out
    # the slice depth as the estimator runs it: Table A.1's 400 mm deepened for an EPAL face at 25 deg
    assert "slice_depth_mm = 440.0" in out
    assert parse_config(out, "printed.toml") == running_settings(load_config(SHIPPED[1]))


def test_a_printed_default_config_passes_its_own_check(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An empty file's effective settings, printed and read back, are a valid config (the slice depth written
    then is one the overlap check accepts) that runs as the defaults do."""
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    assert cli.main(["check-config", str(empty), "--print"]) == 0
    out, _ = capsys.readouterr()
    printed = tmp_path / "printed.toml"
    printed.write_text(out)
    assert cli.main(["check-config", str(printed)]) == 0
    assert load_config(printed) == running_settings(load_config(empty))


def test_check_config_print_shows_a_custom_pallet_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # configs/palletd.toml with its commented [pallet.custom.cpx] example switched on
    text = (ROOT / "configs" / "palletd.toml").read_text()
    lines = text.splitlines()
    start = lines.index("# [pallet.custom.cpx]")
    end = lines.index("", start)
    lines[start:end] = [line.removeprefix("# ") for line in lines[start:end]]
    cfg = tmp_path / "custom.toml"
    cfg.write_text("\n".join(lines) + "\n")
    assert cli.main(["check-config", str(cfg), "--print"]) == 0
    out, _ = capsys.readouterr()
    assert "[pallet.custom.cpx]\nface_width_mm = 1000.0  # width of the face the camera sees\n" in out
    assert "block_x_mm = [[0.0, 100.0], [450.0, 550.0], [900.0, 1000.0]]  # blocks" in out
    assert parse_config(out, "printed.toml") == running_settings(load_config(cfg))


def test_check_config_bad_prints_startup_lines(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[modbus]\nprot = 502\n[estimator]\nslice_step_mm = 1100\n")
    assert cli.main(["check-config", str(bad)]) == 2
    out, err = capsys.readouterr()
    with pytest.raises(ConfigError) as info:
        load_config(bad)
    assert out == "" and err.strip() == str(info.value)
    assert err.splitlines() == [f"{bad}:2: unknown key 'modbus.prot' (did you mean 'port'?)",
                                f"{bad}:4: estimator.slice_step_mm = 1100: must be <= 1000"]


def test_check_config_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["check-config", str(tmp_path / "nope.toml")]) == 2
    assert "nope.toml: config file not found" in capsys.readouterr().err


def test_check_config_subprocess() -> None:
    exe = Path(sys.executable).with_name("palletd")
    if not exe.exists():
        pytest.skip(f"{exe} not installed (pip install -e .)")
    done = subprocess.run([str(exe), "check-config", "configs/palletd.toml"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stderr.strip() == "configs/palletd.toml: ok"
