"""`sg2loc localize`: one sequence window, step by step, with its record and JSON."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from .common import UserError, add_encoder_option, grid_of_dataset, add_learned_options, add_run_options, oracle_notice, describe_learned, learned_config_of, root_of, run_config, scene_folder, train_progress, write_output


def cmd_localize(args) -> int:
    import numpy as np
    from tqdm import tqdm

    from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig
    from sg2loc.io.datasets.pairing import pairings
    from sg2loc.experiments.windows import make_window, seen_graph
    from sg2loc.core.localizer import Localizer
    from sg2loc.learned.choice import encoder_title

    scene_folder(args)
    cfg = run_config(args)
    root = root_of(args)
    root._check(args.scene)
    cfg, grid_note = grid_of_dataset(cfg, args, root, [args.scene])
    if grid_note:
        print(grid_note, file=sys.stderr)
    pr = pairings(root, [args.scene])[0]
    if args.own_map:
        pr = type(pr)(args.scene, args.scene, np.eye(4))
    if not args.sequence and not root.scenes[args.scene].sequences:
        raise UserError(f"scene {args.scene!r} has no query sequences ({root.root / args.scene / 'sequences'} is empty)")
    sequence = args.sequence or root.scenes[args.scene].sequences[0]
    seq = root.sequence(args.scene, sequence)
    length = args.length if args.length is not None else max(1, min(10, len(seq) - args.start))
    win = make_window(root, pr, sequence, args.start, length)
    sg = root.scene_graph(pr.map_scene)
    learned_src = None
    if args.encoder == "learned":
        from sg2loc.learned.choice import LearnedEncoderFactory

        lcfg = learned_config_of(args)
        progress = train_progress(False)
        enc, learned_src = LearnedEncoderFactory(lcfg).get(
            root, pr.map_scene, cfg.patch_grid, seq.intrinsics, sg,
            progress=(lambda st, d, t: progress(pr.map_scene, st, d, t)))
        print(describe_learned(learned_src), file=sys.stderr)
    else:
        oracle_notice(args.encoder, root, [pr.map_scene], quiet=True)  # the run's first line names it
        enc = SimulatedEncoder(sg, tuple(cfg.patch_grid), SimulatedEncoderConfig(seed=cfg.seed), seen=seen_graph(root, pr))
    loc = Localizer(sg, win, enc, cfg)
    print(f"localizing {args.scene}/{sequence} frames {args.start}..{args.start + length - 1} "
          f"against map {pr.map_scene} ({len(sg.objects)} objects), preset {args.preset}, patch grid "
          f"{cfg.patch_grid[0]}x{cfg.patch_grid[1]}, encoder {encoder_title(args.encoder)}")
    snaps, stage = [], {}
    bar, cur = None, None
    t0 = time.perf_counter()
    for s in loc.run():
        snaps.append(s)
        for k, v in s.timings.items():
            stage[k] = stage.get(k, 0.0) + v
        if s.phase != "update":
            continue
        if cur != s.round:  # a new round: a new progress bar
            if bar:
                bar.close()
            cur = s.round
            bar = tqdm(total=length, desc=f"round {s.round + 1}/{s.n_rounds} stride {s.stride}",
                       unit="frame", file=sys.stderr, leave=True)
        err = "" if s.pos_error is None else f"{s.pos_error:.2f} m {s.rot_error:.1f}°"
        bar.set_postfix_str(f"N={s.n_particles} ESS={s.ess:.0f} {err}")
        bar.update(1)
    if bar:
        bar.close()
    total = time.perf_counter() - t0
    done = snaps[-1]
    st = done.state
    res = {
        "scene": args.scene, "map": pr.map_scene, "sequence": sequence, "start": args.start,
        "length": length, "preset": args.preset, "seed": cfg.seed, "encoder": args.encoder,
        "encoder_title": encoder_title(args.encoder), "upper_bound": args.encoder == "simulated",
        "patch_grid": [int(v) for v in cfg.patch_grid], "config": cfg.to_dict(),
        "encoder_source": None if learned_src is None else {**learned_src.as_dict(), "config": lcfg.to_dict()},
        "final_pose": np.asarray(done.mle_pose).tolist(),
        "position_error_m": done.pos_error, "rotation_error_deg": done.rot_error,
        "coarse_pose": np.asarray(st.round_mles[-1]).tolist(),
        "refine": None if st.refine is None else {
            "accepted": st.refine.accepted, "best_frame": st.refine.best_frame,
            "inliers": st.refine.inliers, "matches": st.refine.matches, "reason": st.refine.reason},
        "depth_refine": None if st.depth_refine is None else {
            k: v for k, v in st.depth_refine.as_dict().items() if k not in ("world_from_cam", "start_pose")},
        "particles_per_update": list(st.round_particles),
        "seeded_modes": [{"round": int(x.round) + 1, "modes": [
            {"centre": [round(float(v), 4) for v in c], "yaw_deg": round(float(np.degrees(y)), 2),
             "mass": float(f"{m:.4g}"), "particles": n} for c, y, m, n in x.state.round_seeds]}
            for x in snaps if x.phase == "reinit"],
        "timings_s": {k: round(v, 4) for k, v in sorted(stage.items())},
        "seconds_total": total, "seconds_per_frame": total / length,
    }
    from sg2loc.core.geometry import pose_errors

    if done.gt_pose is not None:
        cpe, cre = pose_errors(st.round_mles[-1], done.gt_pose)
        res["coarse_position_error_m"], res["coarse_rotation_error_deg"] = cpe, cre
    print("final pose (world_from_cam):")
    for row in np.asarray(done.mle_pose):
        print("  " + " ".join(f"{v:+.4f}" for v in row))
    if done.pos_error is not None:
        print(f"error: {done.pos_error:.3f} m, {done.rot_error:.2f}°   (filter before refinement: "
              f"{res['coarse_position_error_m']:.3f} m, {res['coarse_rotation_error_deg']:.2f}°)")
    if st.refine is not None:
        print(f"PnP refinement: {'accepted' if st.refine.accepted else 'not accepted'} — {st.refine.reason}")
    if st.depth_refine is not None:
        d = st.depth_refine
        print(f"depth refinement: {'accepted' if d.accepted else 'not accepted'} — {d.reason}; "
              f"correction {d.delta_m:.3f} m {d.delta_yaw_deg:+.2f}° yaw; cost {d.cost_before:.3f} -> "
              f"{d.cost_after:.3f}, inliers {d.inliers_before:.0%} -> {d.inliers_after:.0%}, RMS "
              f"{d.rms_before * 100:.1f} -> {d.rms_after * 100:.1f} cm, semantic {d.semantic_before:.3f} -> "
              f"{d.semantic_after:.3f} ({d.points} points, frames {d.frames[0] if d.frames else '-'}.."
              f"{d.frames[-1] if d.frames else '-'}, {d.seconds:.2f} s)")
    for r in res["seeded_modes"]:
        if len(r["modes"]) > 1:  # a multi-mode re-initialisation (rounds.reinit_modes)
            print(f"round {r['round']} started around {len(r['modes'])} modes (mass, particles): "
                  + ", ".join(f"{m['mass']:.2g}/{m['particles']}" for m in r["modes"]))
    print("particles per update: " + " ".join(str(n) for n in st.round_particles))
    print("time per stage (s; raycast/semantic/depth/ssim are thread-seconds on "
          f"{loc.caster.threads} threads): " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(stage.items())))
    print(f"total {total:.2f} s, {total / length:.2f} s/frame")
    if args.json:
        write_output(Path(args.json), (json.dumps(res, indent=1) + "\n").encode())
        print(f"wrote {args.json}")
    if args.record:
        from sg2loc.io.recording import write_recording

        try:
            write_recording(args.record, snaps, {"result": res, "config": cfg.to_dict()})
        except OSError as e:
            raise UserError(f"{args.record}: cannot write the recording ({e.strerror or e})") from None
        print(f"recorded {len(snaps)} snapshots to {args.record}")
    return 0


def add_parsers(sub) -> None:
    """Register localize on the `sg2loc` subparsers."""
    s = sub.add_parser("localize", help="localize one sequence window")
    s.add_argument("--scene", required=True, help="a scene name, a scene folder, or a folder of scenes")
    s.add_argument("--sequence")
    s.add_argument("--start", type=int, default=0)
    s.add_argument("--length", type=int)
    s.add_argument("--own-map", action="store_true",
                   help="localize against the scene's own map instead of the cross-temporal one")
    s.add_argument("--record", help="write the snapshots to this file")
    s.add_argument("--json", help="write the result as JSON")
    add_encoder_option(s, ("learned", "simulated"))
    add_learned_options(s)
    add_run_options(s)
    s.set_defaults(fn=cmd_localize)
