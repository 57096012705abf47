-- Statistics of a tsfreq manifest folder, one named view per statistic.
--
-- tsfreq.manifests.stats opens an in-memory DuckDB, defines the base relations below and
-- then runs this file. Every view is grouped by the partition key (dataset, model, split,
-- hz) and can be queried on its own with `tsfreq query OUT "SELECT * FROM <view>"`.
--
-- Base relations (defined by stats.py, not here):
--   manifests   every kept anchor: the MANIFEST schema, read with hive partitioning
--   dropped     every dropped grid point or anchor: the DROPPED schema
--   timeline    the timelines the manifests were built from: the TIMELINE schema
--   partitions  one row per partition listed in release.json, with the contract's
--               window lengths from its manifest.json:
--               path, dataset, model, split, hz, hz_label, rows, dropped_rows,
--               content_hash, dropped_content_hash, history_s, future_s
--               (history_s = (history_steps - 1) * history_step_s: the window [t - history_s, t];
--                future_s  = future_steps * future_step_s:        the window [t, t + future_s])
--
-- Conventions: times in seconds (_s) or milliseconds (_ms), speeds in m/s (_mps),
-- distances in metres (_m); fractions in [0, 1]. "Consecutive anchors" are neighbours in
-- time among the kept anchors of one scene and one phase replica: a dropped anchor
-- widens the gap between its kept neighbours, it is never skipped over silently.


-- anchor_steps: every kept anchor with the next kept anchor of its scene and replica.
-- The base of all consecutive-anchor statistics. next_* are NULL for a scene's last anchor.
CREATE VIEW anchor_steps AS
SELECT
    dataset, model, split, hz, scene_id, replica, frame, t_us, x, y,
    lead(t_us) OVER w AS next_t_us,
    lead(x) OVER w AS next_x,
    lead(y) OVER w AS next_y
FROM manifests
WINDOW w AS (PARTITION BY dataset, model, split, hz, scene_id, replica ORDER BY t_us);


-- anchor_pairs: one row per pair of consecutive anchors, keyed by the earlier anchor.
-- gap_s: time between them. pose_displacement_m: straight-line distance between the two
-- anchors' global poses (x, y of the manifest rows, copied from the timeline's global pose
-- at the anchor frame); NULL where either pose is missing.
CREATE VIEW anchor_pairs AS
SELECT
    dataset, model, split, hz, scene_id, replica, t_us, next_t_us,
    (next_t_us - t_us) / 1e6 AS gap_s,
    CASE WHEN x IS NOT NULL AND y IS NOT NULL AND next_x IS NOT NULL AND next_y IS NOT NULL
         THEN sqrt((next_x - x) ^ 2 + (next_y - y) ^ 2) END AS pose_displacement_m
FROM anchor_steps
WHERE next_t_us IS NOT NULL;


-- trajectory_displacement: for pairs without global poses, the distance from the earlier
-- anchor to where its own future trajectory (anchor ego frame, origin at the anchor) is
-- after gap_s, interpolated linearly between the bracketing future points (the anchor
-- itself is the point dt = 0). NULL when gap_s lies beyond the future horizon: the
-- trajectory is never extrapolated.
CREATE VIEW trajectory_displacement AS
WITH bracketed AS (
    SELECT
        p.dataset, p.model, p.split, p.hz, p.scene_id, p.replica, p.t_us, p.gap_s,
        list_filter(m.future, lambda q: q.dt_s < p.gap_s)[-1] AS lo,
        list_filter(m.future, lambda q: q.dt_s >= p.gap_s)[1] AS hi
    FROM anchor_pairs AS p
    JOIN manifests AS m USING (dataset, model, split, hz, scene_id, replica, t_us)
    WHERE p.pose_displacement_m IS NULL
),
interpolated AS (
    SELECT
        *,
        (gap_s - coalesce(lo.dt_s, 0.0)) / (hi.dt_s - coalesce(lo.dt_s, 0.0)) AS w
    FROM bracketed
)
SELECT
    dataset, model, split, hz, scene_id, replica, t_us, gap_s,
    sqrt(
        (coalesce(lo.x, 0.0) + w * (hi.x - coalesce(lo.x, 0.0))) ^ 2
        + (coalesce(lo.y, 0.0) + w * (hi.y - coalesce(lo.y, 0.0))) ^ 2
    ) AS trajectory_displacement_m
FROM interpolated;


-- pair_displacement: the displacement of every pair with the source it came from:
-- 'global_pose' where both anchors have one, else 'future_trajectory' (NULL value when
-- the gap lies beyond the future horizon).
CREATE VIEW pair_displacement AS
SELECT dataset, model, split, hz, scene_id, replica, t_us, gap_s,
       pose_displacement_m AS displacement_m, 'global_pose' AS displacement_source
FROM anchor_pairs
WHERE pose_displacement_m IS NOT NULL
UNION ALL
SELECT dataset, model, split, hz, scene_id, replica, t_us, gap_s,
       trajectory_displacement_m AS displacement_m, 'future_trajectory' AS displacement_source
FROM trajectory_displacement;


-- context_uses: one row per (anchor, context frame): the native frame each context
-- offset of the contract resolved to.
CREATE VIEW context_uses AS
SELECT dataset, model, split, hz, scene_id, replica, t_us, context_frame
FROM (
    SELECT dataset, model, split, hz, scene_id, replica, t_us,
           unnest(list_transform(context_frames, lambda c: c.frame)) AS context_frame
    FROM manifests
)
WHERE context_frame IS NOT NULL;


-- stat_anchors: kept anchors, scenes with at least one anchor, phase replicas.
CREATE VIEW stat_anchors AS
SELECT dataset, model, split, hz,
       count(*) AS anchors,
       count(DISTINCT scene_id) AS scenes,
       count(DISTINCT replica) AS replicas
FROM manifests
GROUP BY dataset, model, split, hz;


-- stat_gaps: time between consecutive anchors (population standard deviation), and the
-- realised frequency: pairs / total gap time = 1 / mean gap. Dropped anchors lower it
-- below the nominal hz; irregular native frame gaps spread the gap distribution.
CREATE VIEW stat_gaps AS
SELECT dataset, model, split, hz,
       count(*) AS pairs,
       count(*) / sum(gap_s) AS realised_hz,
       avg(gap_s) AS gap_mean_s,
       stddev_pop(gap_s) AS gap_std_s,
       min(gap_s) AS gap_min_s,
       max(gap_s) AS gap_max_s
FROM anchor_pairs
GROUP BY dataset, model, split, hz;


-- stat_snap: distance between each grid point and the native frame it snapped to.
CREATE VIEW stat_snap AS
SELECT dataset, model, split, hz,
       avg(abs(snap_error_us)) / 1e3 AS snap_abs_mean_ms,
       max(abs(snap_error_us)) / 1e3 AS snap_abs_max_ms
FROM manifests
GROUP BY dataset, model, split, hz;


-- stat_overlap: the fraction of a window that consecutive anchors share, averaged over
-- pairs. Two anchors gap_s apart share max(0, W - gap_s) / W of a window of length W;
-- future window [t, t + future_s], history window [t - history_s, t]. history_overlap is
-- NULL for contracts whose history is the current state only (history_s = 0).
CREATE VIEW stat_overlap AS
SELECT p.dataset, p.model, p.split, p.hz,
       any_value(w.future_s) AS future_window_s,
       avg(greatest(0.0, w.future_s - p.gap_s) / w.future_s) AS future_overlap,
       any_value(w.history_s) AS history_window_s,
       avg(CASE WHEN w.history_s > 0 THEN greatest(0.0, w.history_s - p.gap_s) / w.history_s END)
           AS history_overlap
FROM anchor_pairs AS p
JOIN partitions AS w USING (dataset, model, split, hz)
GROUP BY p.dataset, p.model, p.split, p.hz;


-- stat_context_reuse: how many anchors use the same native frame as a context frame,
-- over the distinct (scene, context frame) pairs: 1.0 means no frame is shared; a
-- contract with context offsets 0.5 s apart at 2 Hz approaches its number of offsets.
CREATE VIEW stat_context_reuse AS
WITH per_frame AS (
    SELECT dataset, model, split, hz, scene_id, context_frame, count(*) AS anchors
    FROM (SELECT DISTINCT dataset, model, split, hz, scene_id, context_frame, replica, t_us FROM context_uses)
    GROUP BY dataset, model, split, hz, scene_id, context_frame
)
SELECT dataset, model, split, hz,
       count(*) AS context_frames_distinct,
       avg(anchors) AS context_reuse_mean,
       max(anchors) AS context_reuse_max
FROM per_frame
GROUP BY dataset, model, split, hz;


-- stat_frames_used: distinct native frames (scene, frame) a partition reads: anchor
-- frames and context frames together (the reconstruction frame is not counted).
CREATE VIEW stat_frames_used AS
SELECT dataset, model, split, hz, count(*) AS native_frames_used
FROM (
    SELECT dataset, model, split, hz, scene_id, frame FROM manifests
    UNION
    SELECT dataset, model, split, hz, scene_id, context_frame AS frame FROM context_uses
)
GROUP BY dataset, model, split, hz;


-- stat_speed: mean ego speed over the kept anchors (m/s).
CREATE VIEW stat_speed AS
SELECT dataset, model, split, hz, avg(speed) AS speed_mean_mps
FROM manifests
GROUP BY dataset, model, split, hz;


-- stat_displacement: mean displacement between consecutive anchors, with its source
-- ('global_pose', 'future_trajectory', or both comma-separated when a partition mixes
-- them) and the number of pairs whose gap lies beyond the future horizon (no value).
CREATE VIEW stat_displacement AS
SELECT dataset, model, split, hz,
       avg(displacement_m) AS displacement_mean_m,
       string_agg(DISTINCT CASE WHEN displacement_m IS NOT NULL THEN displacement_source END, ','
                  ORDER BY CASE WHEN displacement_m IS NOT NULL THEN displacement_source END)
           AS displacement_source,
       count(*) FILTER (WHERE displacement_m IS NULL) AS displacement_beyond_horizon
FROM pair_displacement
GROUP BY dataset, model, split, hz;


-- stat_dropped_by_reason: dropped grid points and anchors per reason (schema.DROP_REASONS).
CREATE VIEW stat_dropped_by_reason AS
SELECT dataset, model, split, hz, reason, count(*) AS dropped
FROM dropped
GROUP BY dataset, model, split, hz, reason;


-- stat_dropped: all dropped grid points and anchors, and the same by reason as a map.
CREATE VIEW stat_dropped AS
SELECT dataset, model, split, hz,
       sum(dropped)::BIGINT AS dropped,
       map(list(reason ORDER BY reason), list(dropped ORDER BY reason)) AS dropped_by_reason
FROM stat_dropped_by_reason
GROUP BY dataset, model, split, hz;


-- stats: every statistic above, one row per partition listed in release.json (a
-- partition with no anchor or no drop still has its row, with zero counts).
CREATE VIEW stats AS
SELECT
    p.dataset, p.model, p.split, p.hz,
    coalesce(a.anchors, 0) AS anchors,
    coalesce(a.scenes, 0) AS scenes,
    coalesce(a.replicas, 0) AS replicas,
    g.realised_hz, g.gap_mean_s, g.gap_std_s, g.gap_min_s, g.gap_max_s,
    s.snap_abs_mean_ms, s.snap_abs_max_ms,
    p.future_s AS future_window_s, o.future_overlap,
    p.history_s AS history_window_s, o.history_overlap,
    c.context_reuse_mean, c.context_reuse_max,
    coalesce(f.native_frames_used, 0) AS native_frames_used,
    v.speed_mean_mps,
    d.displacement_mean_m, d.displacement_source, d.displacement_beyond_horizon,
    coalesce(x.dropped, 0) AS dropped,
    coalesce(x.dropped_by_reason, MAP {}::MAP(VARCHAR, BIGINT)) AS dropped_by_reason
FROM partitions AS p
LEFT JOIN stat_anchors AS a USING (dataset, model, split, hz)
LEFT JOIN stat_gaps AS g USING (dataset, model, split, hz)
LEFT JOIN stat_snap AS s USING (dataset, model, split, hz)
LEFT JOIN stat_overlap AS o USING (dataset, model, split, hz)
LEFT JOIN stat_context_reuse AS c USING (dataset, model, split, hz)
LEFT JOIN stat_frames_used AS f USING (dataset, model, split, hz)
LEFT JOIN stat_speed AS v USING (dataset, model, split, hz)
LEFT JOIN stat_displacement AS d USING (dataset, model, split, hz)
LEFT JOIN stat_dropped AS x USING (dataset, model, split, hz)
ORDER BY p.dataset, p.model, p.split, p.hz;


-- plan_iterations(reference_hz, n_epochs, batch): epochs per training frequency that
-- match the optimizer-step count of n_epochs at reference_hz, per dataset and model, from
-- the real anchor counts (steps per epoch = ceil(anchors / batch)). approx_epochs is the
-- study's approximation n_epochs * reference_hz / hz (training volume ~ frequency x
-- epochs); approx_step_error is how far its step count is from the reference's.
CREATE MACRO plan_iterations(reference_hz, n_epochs, batch) AS TABLE
WITH train AS (
    SELECT p.dataset, p.model, p.hz, coalesce(a.anchors, 0) AS anchors,
           ceil(coalesce(a.anchors, 0) / batch)::BIGINT AS steps_per_epoch
    FROM partitions AS p
    LEFT JOIN stat_anchors AS a USING (dataset, model, split, hz)
    WHERE p.split = 'train'
),
reference AS (
    SELECT dataset, model, anchors AS reference_anchors, n_epochs * steps_per_epoch AS reference_steps
    FROM train
    WHERE abs(hz - reference_hz) < 1e-6
)
SELECT
    t.dataset, t.model, t.hz, t.anchors, t.steps_per_epoch,
    r.reference_steps,
    r.reference_steps / nullif(t.steps_per_epoch, 0) AS matched_epochs,
    n_epochs * reference_hz / t.hz AS approx_epochs,
    n_epochs * reference_hz / t.hz * t.steps_per_epoch AS approx_steps,
    n_epochs * reference_hz / t.hz * t.steps_per_epoch / nullif(r.reference_steps, 0) - 1 AS approx_step_error
FROM train AS t
JOIN reference AS r USING (dataset, model)
ORDER BY t.dataset, t.model, t.hz;
