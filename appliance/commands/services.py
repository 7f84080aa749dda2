"""``appliance services``: the service modules and their declared settings.

``appliance services`` lists the modules (services/*.py) with their first docstring line;
``--doc NAME`` prints a module's settings (common ones included) as generated from its
declarations; ``--check-config FILE`` checks a whole config (every table) the way
``appliance up`` does before it starts anything; ``--write-docs`` regenerates the
``Settings (...):`` blocks of the modules' docstrings from the declarations.
"""

from __future__ import annotations

import sys


def register(sub, groups) -> None:
    p = sub.add_parser("services", help="list service modules, their settings; check a config",
                       description=__doc__)
    p.add_argument("--doc", metavar="NAME", default=None, help="print the settings of services/NAME.py")
    p.add_argument("--check-config", metavar="FILE", default=None, help="check a config as appliance up does")
    p.add_argument("--write-docs", action="store_true", help="regenerate the settings blocks of the docstrings")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.service import config_check as cc

    if args.check_config:
        from appliance.service.config import load_config

        cc.check_config(load_config(args.check_config), args.check_config)
        print(f"{args.check_config}: OK")
        return 0
    if args.write_docs:
        changed = cc.write_docs()
        print("\n".join(changed) if changed else "all settings blocks are up to date")
        return 0
    if args.doc:
        if args.doc not in cc.service_modules():
            from appliance.errors import ConfigError
            from appliance.service.config import did_you_mean

            raise ConfigError(f"no services/{args.doc}.py{did_you_mean(args.doc, cc.service_modules())}")
        cls = cc.service_class(args.doc)
        print(f"[services.<name>] module = {args.doc!r}: {(cls.__doc__ or '').strip()}")
        print(cc.settings_block(cls.declared_settings()))
        return 0
    for module in cc.service_modules():
        doc = (sys.modules.get(f"services.{module}") or __import__(f"services.{module}", fromlist=["x"])).__doc__ or ""
        print(f"{module:16s} {doc.strip().splitlines()[0] if doc.strip() else ''}")
    return 0
