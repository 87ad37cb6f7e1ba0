"""PLC commands applied between frames: enable/disable, reset, pallet type — the sequence never goes back."""

from __future__ import annotations

from appliance.appliance import Appliance
from appliance.service import ServiceNotifier
from appliance.settings import Settings
from drivers.simulator import SimulatedD415
from tests.conftest import untimed


def test_commands_take_effect_and_the_sequence_only_grows() -> None:
    src = SimulatedD415(scenario="still", seed=8, n_frames=40)
    src.open()
    app = Appliance(Settings(), src, notifier=ServiceNotifier(environ={}))
    seqs, tracked = [], []
    for i, frame in enumerate(src):
        if i == 10:
            app.commands.apply("modbus", {"enabled": 0})
        if i == 14:
            app.commands.apply("modbus", {"enabled": 1})
        if i == 25:
            app.commands.apply("modbus", {"reset": 1})
        if i == 30:
            app.commands.apply("modbus", {"pallet_type": app.types.index("epal-long")})
        app._process(frame)
        snap = app.box.latest()
        seqs.append(snap.sequence)
        tracked.append(snap.tracked_valid)
    assert seqs == list(range(1, 41))
    assert tracked[9] and not any(tracked[10:14])           # disabled: nothing valid
    assert app.box.latest().reason != "disabled"
    assert any(tracked[14:25])                              # enabled again: the track comes back
    assert not tracked[25]                                  # reset: the track starts over
    assert app.pipeline.pallet.name == "epal-long"


def test_the_plc_selects_a_catalogue_type_by_its_index_and_tracks_it() -> None:
    """A built-in type of the catalogue (issue 19) by the PLC's pallet type index (built-ins first, in
    ``BUILTIN``'s order): the pipeline switches to it and finds that pallet in type-gma-notched shots."""
    src = SimulatedD415(scenario="type-gma-notched", seed=8, n_frames=6)
    src.open()
    app = Appliance(untimed(Settings()), src, notifier=ServiceNotifier(environ={}))
    index = app.types.index("gma-notched")
    assert app.types[:2] == ["epal", "epal-long"] and index == 13
    app.commands.apply("modbus", {"pallet_type": index})
    accepted = 0
    for frame in src:
        app._process(frame)
        accepted += app.box.latest().pose_valid
    assert app.pipeline.pallet.name == "gma-notched"
    assert accepted >= 4


def test_the_plc_reaches_a_custom_type_after_the_catalogue_and_nothing_beyond() -> None:
    """The config's custom types come after the 16 built-ins (index 16 on): the schema's range reaches them (it
    stopped at 15 when the catalogue took 0-15), and an index past the last configured type is refused."""
    import dataclasses

    import pytest

    from appliance.settings import CustomPalletSettings
    from fieldbus.commands import CommandRefusedError

    base = Settings()
    custom = CustomPalletSettings(face_width_mm=1000, height_mm=150, length_mm=1200,
                                  block_x_mm=[[0, 100], [440, 560], [900, 1000]], pocket_height_mm=125)
    settings = dataclasses.replace(base, pallet=dataclasses.replace(base.pallet, custom={"plastic": custom}))
    src = SimulatedD415(scenario="floor", seed=8, n_frames=2)
    src.open()
    app = Appliance(settings, src, notifier=ServiceNotifier(environ={}))
    index = app.types.index("plastic")
    assert index == 16
    app.commands.apply("modbus", {"pallet_type": index})
    app._process(next(iter(src)))
    assert app.pipeline.pallet.name == "plastic"
    with pytest.raises(CommandRefusedError):
        app.commands.apply("modbus", {"pallet_type": index + 1})
