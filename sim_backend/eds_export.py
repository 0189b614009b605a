"""Write the emulated drive's EDS from the object dictionary in sim_backend/od.py.

    python -m sim_backend.eds_export            # rewrites sim_backend/data/ppf-sim-drive.eds
    python -m sim_backend.eds_export --check    # exit 1 if the shipped file is out of date

The shipped EDS is what an integrator loads in a CANopen master (canopen's
`RemoteNode(node_id, "ppf-sim-drive.eds")`, a CANopen tool); tests check that it describes
exactly the object dictionary the simulator serves (tests/unit/test_sim_eds.py).
"""

from __future__ import annotations

import argparse
import io
import re
import sys
from pathlib import Path

import canopen
from canopen.objectdictionary import ObjectDictionary, ODVariable

from hw import cia402_codec as c
from sim_backend.od import (
    PRODUCT_CODE,
    REVISION_NUMBER,
    VENDOR_ID,
    cia402_object_dictionary,
)

EDS_PATH = Path(__file__).with_name("data") / "ppf-sim-drive.eds"
_BAUD_RATES = {10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000}
_NOT_MAPPABLE = (c.SUPPORTED_DRIVE_MODES,)


def eds_object_dictionary() -> ObjectDictionary:
    """The drive's OD with node-ID-relative defaults ($NODEID) and the device information."""
    od = cia402_object_dictionary(0)
    info = od.device_information
    info.vendor_name = "ppf-driver (emulated drive; the vendor ID is not a CiA-assigned one)"
    info.vendor_number = VENDOR_ID
    info.product_name = "ppf-driver emulated CiA 402 velocity drive"
    info.product_number = PRODUCT_CODE
    info.revision_number = REVISION_NUMBER
    info.order_code = "sim_backend.drive.EmulatedDrive"
    info.simple_boot_up_slave = True
    info.granularity = 8
    info.nr_of_RXPDO = 4  # type: ignore[assignment]  # canopen annotates these as bool
    info.nr_of_TXPDO = 4  # type: ignore[assignment]
    info.allowed_baudrates = set(_BAUD_RATES)
    for obj in od.values():
        for var in [obj] if isinstance(obj, ODVariable) else list(obj.values()):
            var.pdo_mappable = var.index >= 0x6000 and var.index not in _NOT_MAPPABLE
            if var.index == c.IDENTITY and var.subindex == 4:
                var.default_raw = "$NODEID+0x0"  # type: ignore[union-attr]  # serial = node ID
            elif var.subindex == 1 and (
                c.RPDO_COMM <= var.index < c.RPDO_COMM + 4
                or c.TPDO_COMM <= var.index < c.TPDO_COMM + 4
            ):
                var.default_raw = f"$NODEID+0x{int(var.default or 0):X}"  # type: ignore[union-attr]
    return od


def eds_text() -> str:
    """The EDS as text, without the export's creation/modification times (stable output)."""
    buffer = io.StringIO()
    canopen.export_od(eds_object_dictionary(), buffer, doc_type="eds")
    text = buffer.getvalue()
    return re.sub(r"^(Creation|Modification)(Date|Time)=.*\n", "", text, flags=re.MULTILINE)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail if the shipped EDS is stale")
    args = parser.parse_args(argv)
    text = eds_text()
    if args.check:
        if EDS_PATH.read_text() != text:
            print(f"{EDS_PATH} is stale: run python -m sim_backend.eds_export", file=sys.stderr)
            return 1
        return 0
    EDS_PATH.write_text(text)
    print(f"wrote {EDS_PATH}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
