"""Writer process for the crash-safety test: appends synthetic episodes until done or killed."""

from __future__ import annotations

import sys

from store_fixtures import slice_frames, synthetic_episode

from raydata.store import StoreWriter

LENGTH, BATCH = 40, 7

if __name__ == "__main__":
    url, total = sys.argv[1], int(sys.argv[2])
    with StoreWriter(url, fps=20) as writer:
        print("opened", flush=True)
        for i in range(total):
            episode = synthetic_episode(i, length=LENGTH)
            if writer.has_source(episode.source_id):
                continue
            # Stream in small batches so kills land inside episodes as well as between them.
            with writer.episode(episode.source_id, episode.task, episode.cameras) as ep:
                for start in range(0, LENGTH, BATCH):
                    ep.append(slice_frames(episode.frames, start, start + BATCH))
            print("committed", i, flush=True)  # lets a slow store's test kill within a later episode
