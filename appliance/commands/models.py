"""``appliance models install|list``: the default inference models (see appliance.inference.models)."""

from __future__ import annotations

import json


def register(sub, groups) -> None:
    p = sub.add_parser("models", help="install / list the inference models (make install runs `models install`)")
    s = p.add_subparsers(dest="models_cmd", metavar="ACTION")
    i = s.add_parser("install", help="download the MediaPipe wheel, convert its models to ONNX, check, store")
    i.add_argument("--dir", default=None, help="models folder (default .cache/models or $APPLIANCE_MODELS_DIR)")
    i.add_argument("--force", action="store_true", help="convert again even when up to date")
    i.set_defaults(func=_install)
    ls = s.add_parser("list", help="installed models, checksums and input shapes")
    ls.add_argument("--dir", default=None)
    ls.add_argument("--json", action="store_true")
    ls.set_defaults(func=_list)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _install(args) -> int:
    from appliance.inference.models import install

    install(args.dir, force=args.force)
    return 0


def _list(args) -> int:
    from appliance.inference.models import load_manifest, models_dir

    m = load_manifest(args.dir)
    if args.json:
        print(json.dumps(m, sort_keys=True))
        return 0
    if not m:
        print(f"no models installed in {args.dir or models_dir()} (run `appliance models install`)")
        return 1
    for name, e in sorted(m["models"].items()):
        print(f"{name:28s} {e['file']:32s} input {e['input']}  sha256 {e['sha256'][:12]}  "
              f"check {e['check_max_rel_diff']:.1e}")
    return 0
