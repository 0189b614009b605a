"""The shipped EDS of the emulated drive: up to date, loads in canopen, describes the OD served.

The simulator's object dictionary is built in code (sim_backend/od.py); the EDS is exported
from it (python -m sim_backend.eds_export) and checked here against it, entry by entry.
"""

from __future__ import annotations

import canopen
import pytest
from canopen.objectdictionary import ObjectDictionary, ODVariable

from sim_backend.eds_export import EDS_PATH, eds_text, main
from sim_backend.od import VENDOR_ID, cia402_object_dictionary


def _variables(od: ObjectDictionary) -> dict[tuple[int, int], ODVariable]:
    out = {}
    for obj in od.values():
        for var in [obj] if isinstance(obj, ODVariable) else list(obj.values()):
            out[(var.index, var.subindex)] = var
    return out


def test_the_shipped_eds_is_what_the_export_writes() -> None:
    assert EDS_PATH.read_text() == eds_text()
    assert main(["--check"]) == 0


def test_a_stale_eds_is_reported(tmp_path, monkeypatch, capsys) -> None:
    stale = tmp_path / "stale.eds"
    stale.write_text(eds_text().replace("DefaultValue=0x20192", "DefaultValue=0x20191"))
    monkeypatch.setattr("sim_backend.eds_export.EDS_PATH", stale)
    assert main(["--check"]) == 1
    assert "is stale" in capsys.readouterr().err


@pytest.mark.parametrize("node_id", [1, 8, 127])
def test_eds_loaded_by_canopen_matches_the_served_od(node_id: int) -> None:
    from_eds = _variables(canopen.import_od(str(EDS_PATH), node_id))
    served = _variables(cia402_object_dictionary(node_id))
    assert from_eds.keys() == served.keys()
    for key, var in served.items():
        eds_var = from_eds[key]
        assert (eds_var.data_type, eds_var.access_type) == (var.data_type, var.access_type), key
        assert eds_var.default == var.default, (hex(key[0]), key[1], eds_var.default, var.default)


def test_eds_declares_the_mandatory_objects_and_identity() -> None:
    od = canopen.import_od(str(EDS_PATH), 5)
    for index in (0x1000, 0x1001, 0x1018):
        assert index in od
    assert od[0x1018][1].default == VENDOR_ID
    assert od[0x1018][4].default == 5  # serial number = node ID
    assert od.device_information.product_number == 0x402
    assert 1_000_000 in od.device_information.allowed_baudrates
