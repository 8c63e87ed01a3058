"""The ``n2m_models`` package (``models/package.xml``) and URL helpers."""

from __future__ import annotations

from pathlib import Path

from pydrake.multibody.parsing import PackageMap, Parser

from n2m_drake.paths import MODELS_DIR

PACKAGE_NAME = "n2m_models"
__all__ = ["MODELS_DIR", "PACKAGE_NAME", "add_package_paths", "package_xml"]


def package_xml() -> Path:
    """Path of ``models/package.xml``."""
    return MODELS_DIR / "package.xml"


def add_package_paths(parser_or_map: Parser | PackageMap) -> PackageMap:
    """Registers ``n2m_models`` in a Parser's (or a bare) PackageMap and returns the map."""
    package_map = (
        parser_or_map.package_map() if isinstance(parser_or_map, Parser) else parser_or_map
    )
    if not package_map.Contains(PACKAGE_NAME):
        package_map.AddPackageXml(str(package_xml()))
    return package_map


def make_parser(plant) -> Parser:
    """A Parser for ``plant`` that knows the ``n2m_models`` package."""
    parser = Parser(plant)
    add_package_paths(parser)
    return parser


def resolve_url(url: str) -> Path:
    """Resolves ``package://`` or ``file://`` URLs (or a plain path) to an existing file.

    Raises FileNotFoundError naming the URL when the package or file is missing.
    """
    if url.startswith("package://"):
        package, _, rel = url[len("package://") :].partition("/")
        package_map = add_package_paths(PackageMap())
        if not package_map.Contains(package):
            raise FileNotFoundError(f"unknown package {package!r} in URL {url!r}")
        path = Path(package_map.GetPath(package)) / rel
    elif url.startswith("file://"):
        path = Path(url[len("file://") :])
    else:
        path = Path(url)
    if not path.is_file():
        raise FileNotFoundError(f"model file for {url!r} not found at {path}")
    return path
