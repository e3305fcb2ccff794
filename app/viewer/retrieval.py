"""The "Scene retrieval" panel: which scene graph of the dataset the query sequence so far is
from, by sequential SceneGraphLoc (sg2loc/experiments/retrieval.py, paper Sec. 4).

The database is the session's dataset's reference scenes (no rescans); the frames are the
window's frames up to the one on screen, embedded by the retrieval's query encoder (the
simulated encoder on the query scene's own graph plus view noise). Per-frame embeddings are
cached, so a step costs one frame's encoding and a matrix product.
"""

from __future__ import annotations

import logging

from sg2loc.experiments.retrieval import QueryEncoder, RetrievalDatabase, rank_frames

log = logging.getLogger("sg2loc.app")
TOP = 6


class RetrievalView:
    def __init__(self, viewer):
        self.viewer = viewer
        g = viewer.target.gui
        with g.add_folder("Scene retrieval", expand_by_default=False):
            self.md = g.add_markdown("<small>ranking of the dataset's scenes for the frames so far</small>")
        self._db = None
        self._enc: QueryEncoder | None = None
        self._patches: dict = {}

    def _database(self) -> RetrievalDatabase:
        if self._db is None:
            root = self.viewer.session.root
            refs = [n for n, i in root.scenes.items() if not i.rescan_of]
            self._db = RetrievalDatabase.from_graphs({n: root.scene_graph(n) for n in refs})
            self._enc = QueryEncoder(tuple(self.viewer.session.config.patch_grid))
        return self._db

    def ranking(self, snap) -> tuple[list[tuple[str, float]], int, str]:
        """(scene, score) best first for frames 0..snap.frame, the frame count, the true scene."""
        s = self.viewer.session
        db = self._database()
        root, scene = s.root, s.spec.scene
        enc = self._enc.encoder_for(root, scene)
        win = s.window
        n = max(int(snap.frame), 0) + 1
        patches = []
        for k in range(min(n, len(win))):
            key = win.keys[k]
            if key not in self._patches:
                self._patches[key] = self._enc.encode_frame(enc, win.frames[k], key)
            patches.append(self._patches[key])
        target = root.scenes[scene].rescan_of or scene
        return rank_frames(db, patches), len(patches), target

    def prepare(self, snap) -> str | None:
        if snap is None:
            return None
        try:
            ranked, n, target = self.ranking(snap)
        except Exception as e:  # noqa: BLE001 - a panel must never break the viewer
            log.debug("retrieval panel failed", exc_info=True)
            return f"<small>retrieval unavailable: {e}</small>"
        rows = ["| # | scene | score |", "|---|---|---|"]
        for i, (name, score) in enumerate(ranked[:TOP]):
            mark = " ✔" if name == target else ""
            rows.append(f"| {i + 1} | {'**' + name + '**' if name == target else name}{mark} | {score:.3f} |")
        rank = next((i for i, (nm, _) in enumerate(ranked) if nm == target), None)
        head = (f"sequential SceneGraphLoc over **{n}** frame{'s' if n > 1 else ''}, "
                f"{len(ranked)} scenes; the query's scene **{target}** is "
                + (f"rank **{rank + 1}**" if rank is not None else "not in the database"))
        return head + "\n\n" + "\n".join(rows)

    def apply(self, text: str | None) -> None:
        if text is not None:
            self.md.content = text
