"""scan layer of lasercal: read laser scans and picked points (detection of scan targets lives beside them)."""

from .picks import read_picks
from .read import SCAN_EXTENSIONS, Scan, ScanPart, looks_like_millimetres, normalise_intensity, read_scan

__all__ = ["SCAN_EXTENSIONS", "Scan", "ScanPart", "looks_like_millimetres", "normalise_intensity", "read_picks",
           "read_scan"]
