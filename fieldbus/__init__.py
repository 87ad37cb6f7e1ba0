"""Fieldbus side of palletd: Modbus TCP and CAN, both generated from one schema.

:mod:`fieldbus.schema` lists every published value and every command once;
the encoders (:mod:`fieldbus.encode`), the servers (:mod:`fieldbus.modbus`,
:mod:`fieldbus.can`), the DBC file and ``docs/fieldbus.md``
(:mod:`fieldbus.generate`) are all derived from it, so the map a PLC engineer
reads cannot drift from what the appliance sends.
"""
