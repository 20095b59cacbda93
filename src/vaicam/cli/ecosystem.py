"""Subcommands ``vaicam export``, ``vaicam render`` and ``vaicam export-trace``.

``register(subparsers)`` adds them to the ``vaicam`` parser. Every command imports its
optional dependency only when run; a missing extra is a one-line
:class:`~vaicam.errors.MissingExtraError` with the install command.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vaicam.cli.common import positive_int
from vaicam.errors import ConfigError


def cmd_export(args: argparse.Namespace) -> int:
    if args.format != "onnx":  # pragma: no cover - argparse restricts the choices
        raise ConfigError(f"unknown export format {args.format!r}")
    from vaicam.ecosystem.onnx_export import export_onnx, onnx_latency_us

    info = export_onnx(args.model, args.out, verify=not args.no_verify)
    diff = info["max_abs_diff"]
    check = f", onnxruntime vs torch max |diff| {diff:.2e}" if diff is not None else ""
    print(f"exported {info['layout']} ensemble ({info['members']} members, "
          f"{info['n_in']} -> {info['n_out']}, opset {info['opset']}){check} -> {args.out}")
    if args.latency:
        print(f"onnxruntime single-thread latency, K={args.latency}: "
              f"{onnx_latency_us(args.out, K=args.latency):.1f} us")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from vaicam.ecosystem.render import render_episode

    out = render_episode(args.episode, args.out, gif=args.gif, fps=args.fps,
                         start_s=args.start, duration_s=args.duration, width=args.width,
                         height=args.height, quality=args.quality)
    print(f"rendered {args.episode} -> {out}")
    return 0


def cmd_export_trace(args: argparse.Namespace) -> int:
    from vaicam.ecosystem.mcap_trace import export_trace

    info = export_trace(args.episode, args.out, rate_hz=args.rate)
    n = sum(info["messages"].values())
    print(f"wrote {n} messages on {len(info['messages'])} topics "
          f"({info['duration_s']:.2f} s) -> {info['file']}")
    return 0


def register(sub) -> None:
    """Add ``export``, ``render`` and ``export-trace`` to the ``vaicam`` subparsers."""
    e = sub.add_parser("export", help="export a trained model (ONNX, normalisation inside)")
    e.add_argument("--model", type=Path, required=True, help="model folder from vaicam train")
    e.add_argument("--format", choices=("onnx",), default="onnx")
    e.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    e.add_argument("--no-verify", action="store_true",
                   help="skip the onnxruntime-vs-torch check (max |diff| <= 1e-5)")
    e.add_argument("--latency", type=positive_int, nargs="?", const=61, default=None,
                   metavar="K", help="also time one call with K candidates (default 61)")
    e.set_defaults(func=cmd_export)

    r = sub.add_parser("render", help="render a saved episode as MP4 (or GIF)")
    r.add_argument("--episode", type=Path, required=True, help="folder from vaicam simulate")
    r.add_argument("--out", type=Path, required=True, help="the .mp4 (or .gif) to write")
    r.add_argument("--gif", action="store_true", help="write a GIF instead of an MP4")
    r.add_argument("--fps", type=float, help="frame rate (default 30, GIF 15)")
    r.add_argument("--start", type=float, default=0.0, help="clip start, episode time [s]")
    r.add_argument("--duration", type=float, help="clip length [s] (default: to the end)")
    r.add_argument("--width", type=positive_int, default=640, help="3D view width [px]")
    r.add_argument("--height", type=positive_int, default=480, help="3D view height [px]")
    r.add_argument("--quality", choices=("auto", "fast", "full"), default="auto",
                   help="'fast' drops MSAA, shadows and reflections (auto: fast on a "
                        "software OpenGL)")
    r.set_defaults(func=cmd_render)

    t = sub.add_parser("export-trace", help="write a saved episode as MCAP (ROS 2 messages)")
    t.add_argument("--episode", type=Path, required=True, help="folder from vaicam simulate")
    t.add_argument("--out", type=Path, required=True, help="the .mcap file to write")
    t.add_argument("--rate", type=float, help="downsample to this rate [Hz] (default: 1 kHz)")
    t.set_defaults(func=cmd_export_trace)
