"""Run in a fresh Python with BLENDER_USER_RESOURCES pointing at an empty folder:
install the built extension zip (enabling it, which extracts its wheels), disable it,
enable and disable it again, and print a JSON report.

Usage: python extension_install_check.py ZIP
"""

import json
import os
import sys

import bpy

MODULE = "bl_ext.user_default.metaball_mocap"


def registered_state():
    """Everything the add-on could leave behind."""
    classes = sorted(n for n in dir(bpy.types) if n.startswith("MOCAP_"))
    handlers = sorted(
        f"{name}:{getattr(h, '__module__', '')}"
        for name in dir(bpy.app.handlers)
        if not name.startswith("_")
        for h in (
            getattr(bpy.app.handlers, name) if isinstance(getattr(bpy.app.handlers, name), list) else []
        )
        if "metaball_mocap" in getattr(h, "__module__", "")
    )
    addon_classes = [
        cls
        for name, module in list(sys.modules.items())
        if name.startswith(MODULE)
        for cls in getattr(module, "classes", ())
    ]
    registered = sorted(cls.__name__ for cls in addon_classes if cls.is_registered)
    return {
        "classes": classes,
        "registered": registered,
        "known_classes": len(addon_classes),
        "scene_property": hasattr(bpy.types.Scene, "mocap"),
        "operators": sorted(n for n in dir(bpy.ops.mocap)),
        "handlers": handlers,
    }


def main(zip_path):
    report = {"user_resources": bpy.utils.resource_path("USER")}
    report["install"] = sorted(
        bpy.ops.extensions.package_install_files(
            filepath=zip_path, repo="user_default", enable_on_install=True
        )
    )
    # Import the bundled wheels from the extension's own site-packages, not this venv's.
    site = bpy.utils.user_resource("EXTENSIONS", path=".local/lib/python3.11/site-packages")
    report["bundled_site_packages"] = sorted(os.listdir(site)) if os.path.isdir(site) else []
    sys.path.insert(0, site)
    report["cycles"] = []
    for cycle in range(2):
        if cycle:  # the first cycle was enabled by the install itself
            bpy.ops.preferences.addon_enable(module=MODULE)
        enabled = registered_state()
        enabled["is_enabled"] = MODULE in bpy.context.preferences.addons
        enabled["check_dependencies"] = sorted(bpy.ops.mocap.check_dependencies())
        enabled["numba_cache_dir"] = os.environ.get("NUMBA_CACHE_DIR", "")
        bpy.ops.preferences.addon_disable(module=MODULE)
        disabled = registered_state()
        disabled["is_enabled"] = MODULE in bpy.context.preferences.addons
        report["cycles"].append({"enabled": enabled, "disabled": disabled})
    bundled = ("numba", "scipy", "cv2", "mcubes")
    report["imported_from"] = {name: sys.modules[name].__file__ for name in bundled}
    print("REPORT" + json.dumps(report), flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
    sys.stderr.flush()
    os._exit(0)  # bpy 4.2 can crash while the interpreter shuts down; the report is out
