//! Messages a viewer understands without plugins: the Foxglove well-known schemas
//! (`foxglove.PoseInFrame`, `foxglove.FrameTransform`, `foxglove.SceneUpdate`) for the robots,
//! the map and the supervisor's cells, and flat Yonder records for plots (loop timing, link
//! delays). JSON-encoded with their JSON Schemas; `docs/recording.md` lists every
//! channel.
//!
//! Units: the thesis's centimetres become metres here (a 3D viewer's unit), angles stay in
//! radians as quaternions about z; plot records carry milliseconds (`_ms` fields). Time is the
//! recording's log time, `{sec, nsec}`.
//!
//! This module must never do I/O.

use serde_json::{Value, json};
use teleop::Pose;
use teleop::env::Map;

/// The fixed frame every pose is in: the room, origin at the map's lower-left corner.
pub const FRAME_MAP: &str = "map";
/// The real robot's frame.
pub const FRAME_ROBOT: &str = "robot";
/// The simulated plant's true posture (simulated stacks only).
pub const FRAME_TRUTH: &str = "robot_truth";
/// The operator's virtual robot.
pub const FRAME_VIRTUAL: &str = "virtual_robot";

/// `foxglove.PoseInFrame`.
pub const POSE_IN_FRAME: &str = "foxglove.PoseInFrame";
/// `foxglove.FrameTransform`.
pub const FRAME_TRANSFORM: &str = "foxglove.FrameTransform";
/// `foxglove.SceneUpdate`.
pub const SCENE_UPDATE: &str = "foxglove.SceneUpdate";
/// Loop timing of one service loop, for plots.
pub const LOOP_TIMING: &str = "yonder.v1.LoopTiming";
/// The link's delays as the robot PC's gateway sees them, for plots.
pub const LINK_DELAYS: &str = "yonder.v1.LinkDelays";
/// One packet's one-way delay, for plots.
pub const ONE_WAY_DELAY: &str = "yonder.v1.OneWayDelay";
/// A command as the operator sent it.
pub const COMMAND_SENT: &str = "yonder.v1.CommandSent";
/// A feedback as the operator received it.
pub const FEEDBACK_RECEIVED: &str = "yonder.v1.FeedbackReceived";
/// An operator stop sent or acknowledged.
pub const STOP_EVENT: &str = "yonder.v1.StopEvent";
/// One clock-sync exchange of the operator with the gateway.
pub const CLOCK_EXCHANGE: &str = "yonder.v1.ClockExchange";
/// A notice, a resync, a change of the link or of the run, at the operator.
pub const OPERATOR_EVENT: &str = "yonder.v1.OperatorEvent";
/// The operator's site recorder's own accounting.
pub const SITE_RECORDER_STATS: &str = "yonder.v1.SiteRecorderStats";

const CM: f64 = 0.01;

/// `{sec, nsec}` of a log time in ns (negative times clamp to 0).
pub fn time(ns: i64) -> Value {
    let ns = ns.max(0);
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn quaternion_z(theta_rad: f64) -> Value {
    let h = 0.5 * theta_rad;
    json!({"x": 0.0, "y": 0.0, "z": h.sin(), "w": h.cos()})
}

fn pose_value(p: Pose, z_m: f64) -> Value {
    json!({
        "position": {"x": p.x * CM, "y": p.y * CM, "z": z_m},
        "orientation": quaternion_z(p.theta),
    })
}

/// A posture (cm, rad) in the map frame.
pub fn pose_in_frame(ns: i64, p: Pose) -> Value {
    json!({"timestamp": time(ns), "frame_id": FRAME_MAP, "pose": pose_value(p, 0.0)})
}

/// The transform from the map frame to `child` at posture `p`.
pub fn frame_transform(ns: i64, child: &str, p: Pose) -> Value {
    json!({
        "timestamp": time(ns),
        "parent_frame_id": FRAME_MAP,
        "child_frame_id": child,
        "translation": {"x": p.x * CM, "y": p.y * CM, "z": 0.0},
        "rotation": quaternion_z(p.theta),
    })
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({"r": r, "g": g, "b": b, "a": a})
}

fn entity(ns: i64, id: &str, cubes: Vec<Value>, cylinders: Vec<Value>, lines: Vec<Value>) -> Value {
    json!({
        "timestamp": time(ns), "frame_id": FRAME_MAP, "id": id,
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": false, "metadata": [],
        "arrows": [], "cubes": cubes, "spheres": [], "cylinders": cylinders, "lines": lines,
        "triangles": [], "texts": [], "models": [],
    })
}

/// The obstacles of `map` as one scene entity `id`: boxes, cylinders and line walls, 30 cm
/// high, and the room's outline.
pub fn map_scene(ns: i64, id: &str, map: &Map) -> Value {
    const H: f64 = 0.3;
    let grey = color(0.55, 0.55, 0.6, 0.9);
    let cubes = map
        .rects()
        .iter()
        .map(|r| {
            json!({
                "pose": pose_value(Pose::new(r.x_cm + r.w_cm / 2.0, r.y_cm + r.h_cm / 2.0, 0.0), H / 2.0),
                "size": {"x": r.w_cm * CM, "y": r.h_cm * CM, "z": H},
                "color": grey,
            })
        })
        .collect();
    let cylinders = map
        .circles()
        .iter()
        .map(|c| {
            json!({
                "pose": pose_value(Pose::new(c.x_cm, c.y_cm, 0.0), H / 2.0),
                "size": {"x": 2.0 * c.r_cm * CM, "y": 2.0 * c.r_cm * CM, "z": H},
                "bottom_scale": 1.0, "top_scale": 1.0, "color": grey,
            })
        })
        .collect();
    let point = |x: f64, y: f64| json!({"x": x * CM, "y": y * CM, "z": 0.0});
    let line = |points: Vec<Value>, c: Value| {
        json!({
            "type": 0, "pose": pose_value(Pose::new(0.0, 0.0, 0.0), 0.0), "thickness": 0.02,
            "scale_invariant": false, "points": points, "color": c, "colors": [], "indices": [],
        })
    };
    let (w, h) = (map.width_cm(), map.height_cm());
    let mut lines = vec![line(
        vec![
            point(0.0, 0.0),
            point(w, 0.0),
            point(w, h),
            point(0.0, h),
            point(0.0, 0.0),
        ],
        color(0.2, 0.2, 0.2, 1.0),
    )];
    lines.extend(map.segments().iter().map(|s| {
        line(
            vec![point(s.x1_cm, s.y1_cm), point(s.x2_cm, s.y2_cm)],
            grey.clone(),
        )
    }));
    json!({"deletions": [], "entities": [entity(ns, id, cubes, cylinders, lines)]})
}

/// The supervisor's occupied cells (p, q) of side `cell_cm` as one scene entity.
pub fn cells_scene(ns: i64, cells: &[(i32, i32)], cell_cm: f64) -> Value {
    let red = color(0.9, 0.2, 0.1, 0.8);
    let cubes = cells
        .iter()
        .map(|&(p, q)| {
            let c = Pose::new(
                (f64::from(p) + 0.5) * cell_cm,
                (f64::from(q) + 0.5) * cell_cm,
                0.0,
            );
            json!({
                "pose": pose_value(c, 0.05),
                "size": {"x": cell_cm * CM, "y": cell_cm * CM, "z": 0.1},
                "color": red,
            })
        })
        .collect();
    json!({"deletions": [], "entities": [entity(ns, "supervisor-cells", cubes, vec![], vec![])]})
}

fn ms(ns: impl Into<f64>) -> f64 {
    ns.into() / 1e6
}

/// One loop of a health report, flat, for plots.
pub fn loop_timing(service: &str, l: &ipc_types::LoopStatV1) -> Value {
    json!({
        "service": service, "loop": l.name(), "ticks": l.ticks, "overruns": l.overruns,
        "lateness_p50_ms": ms(l.lateness_p50_ns as f64), "lateness_p99_ms": ms(l.lateness_p99_ns as f64),
        "lateness_max_ms": ms(l.lateness_max_ns as f64), "compute_p99_ms": ms(l.compute_p99_ns as f64),
        "compute_max_ms": ms(l.compute_max_ns as f64),
    })
}

/// `link/state`, flat, for plots.
pub fn link_delays(l: &ipc_types::LinkStateV2) -> Value {
    LinkFigures {
        up: l.up != 0,
        rtt_last_ns: l.rtt_last_ns as f64,
        rtt_p50_ns: l.rtt_p50_ns as f64,
        local_to_remote_ns: l.one_way_local_to_remote_ns as f64,
        remote_to_local_ns: l.one_way_remote_to_local_ns as f64,
        clock_offset_ns: l.clock_offset_ns as f64,
        loss_ppm: u64::from(l.loss_ppm),
    }
    .json()
}

/// The figures of a `yonder.v1.LinkDelays` record, ns (what is not known yet: 0).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LinkFigures {
    pub up: bool,
    pub rtt_last_ns: f64,
    pub rtt_p50_ns: f64,
    pub local_to_remote_ns: f64,
    pub remote_to_local_ns: f64,
    pub clock_offset_ns: f64,
    pub loss_ppm: u64,
}

impl LinkFigures {
    /// The record.
    pub fn json(&self) -> Value {
        json!({
            "up": self.up, "rtt_last_ms": ms(self.rtt_last_ns), "rtt_p50_ms": ms(self.rtt_p50_ns),
            "one_way_local_to_remote_ms": ms(self.local_to_remote_ns),
            "one_way_remote_to_local_ms": ms(self.remote_to_local_ns),
            "clock_offset_ms": ms(self.clock_offset_ns), "loss_ppm": self.loss_ppm,
        })
    }
}

/// An operator stop: `event` is `sent` (its first datagram), `resent` or `acknowledged`.
pub fn stop_event(event: &str, stop_id: u32, at_ns: i64) -> Value {
    json!({"event": event, "stop_id": stop_id, "at_ns": at_ns})
}

/// One clock-sync exchange: the four stamps (t1, t4 the operator's clock; t2, t3 the
/// robot's), the round trip, the offset (robot − operator) estimated after it, and the
/// one-way delays it gives with that offset.
pub fn clock_exchange(t: [i64; 4], rtt_ns: i64, offset_ns: Option<i64>) -> Value {
    let [t1, t2, t3, t4] = t;
    let up = offset_ns.map(|o| ms((t2 - (t1 + o)) as f64));
    let down = offset_ns.map(|o| ms((t4 - (t3 - o)) as f64));
    json!({"t1_ns": t1, "t2_ns": t2, "t3_ns": t3, "t4_ns": t4, "rtt_ms": ms(rtt_ns as f64),
           "offset_ms": offset_ns.map(|o| ms(o as f64)), "local_to_remote_ms": up,
           "remote_to_local_ms": down})
}

/// One packet's one-way delay: `direction` is `local_to_remote` or `remote_to_local`.
pub fn one_way_delay(direction: &str, index: u32, delay_ns: i64) -> Value {
    json!({"direction": direction, "index": index, "delay_ms": ms(delay_ns as f64)})
}

/// A command u_r(i) as the operator issued it (issue time on the operator's clock).
pub fn command_sent(index: u32, epoch: u64, v_cm_s: f64, omega_rad_s: f64, issue_ns: i64) -> Value {
    json!({"index": index, "epoch": epoch, "v_cm_s": v_cm_s, "omega_rad_s": omega_rad_s,
           "issue_ns": issue_ns})
}

/// What a feedback carried: j, P_r(j) and, from a real robot, the ranges d_r(j) (cm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedbackFields {
    pub j: u32,
    pub epoch: u64,
    pub pose: Pose,
    pub ranges_cm: Option<[f64; 5]>,
    pub flags: u32,
}

/// A feedback (j, P_r(j), d_r(j)) as the operator received it; `measured_ns` is the robot's
/// measurement time on the operator's clock when the clocks were in sync.
pub fn feedback_received(f: &FeedbackFields, measured_ns: Option<i64>, received_ns: i64) -> Value {
    let p = f.pose;
    json!({"j": f.j, "epoch": f.epoch, "x_cm": p.x, "y_cm": p.y, "theta_rad": p.theta,
           "ranges_cm": f.ranges_cm, "measured_ns": measured_ns, "received_ns": received_ns,
           "flags": f.flags})
}

// ---------------------------------------------------------------------------- the schemas

fn object(props: Value) -> Value {
    json!({"type": "object", "properties": props})
}

fn time_schema() -> Value {
    object(json!({"sec": {"type": "integer", "minimum": 0},
                  "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}))
}

fn vec3() -> Value {
    object(json!({"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}))
}

fn quat() -> Value {
    object(json!({"x": {"type": "number"}, "y": {"type": "number"},
                  "z": {"type": "number"}, "w": {"type": "number"}}))
}

fn pose_schema() -> Value {
    object(json!({"position": vec3(), "orientation": quat()}))
}

fn color_schema() -> Value {
    object(json!({"r": {"type": "number"}, "g": {"type": "number"},
                  "b": {"type": "number"}, "a": {"type": "number"}}))
}

fn array_of(items: Value) -> Value {
    json!({"type": "array", "items": items})
}

fn titled(title: &str, mut s: Value) -> Value {
    s["title"] = json!(title);
    s["$schema"] = json!("https://json-schema.org/draft/2020-12/schema");
    s
}

/// The JSON Schema of a schema name this module writes, or `None` for an unknown name.
pub fn schema(name: &str) -> Option<Value> {
    let num = json!({"type": "number"});
    let int = json!({"type": "integer"});
    let string = json!({"type": "string"});
    let s = match name {
        POSE_IN_FRAME => object(json!({"timestamp": time_schema(), "frame_id": string,
                                       "pose": pose_schema()})),
        FRAME_TRANSFORM => object(json!({
            "timestamp": time_schema(), "parent_frame_id": string, "child_frame_id": string,
            "translation": vec3(), "rotation": quat(),
        })),
        SCENE_UPDATE => {
            let cube =
                object(json!({"pose": pose_schema(), "size": vec3(), "color": color_schema()}));
            let cylinder = object(json!({"pose": pose_schema(), "size": vec3(),
                "bottom_scale": num, "top_scale": num, "color": color_schema()}));
            let line = object(json!({"type": int, "pose": pose_schema(), "thickness": num,
                "scale_invariant": {"type": "boolean"}, "points": array_of(vec3()),
                "color": color_schema(), "colors": array_of(color_schema()),
                "indices": array_of(int.clone())}));
            let entity = object(json!({
                "timestamp": time_schema(), "frame_id": string, "id": string,
                "lifetime": time_schema(), "frame_locked": {"type": "boolean"},
                "metadata": array_of(object(json!({"key": string, "value": string}))),
                "arrows": array_of(json!({})), "cubes": array_of(cube), "spheres": array_of(json!({})),
                "cylinders": array_of(cylinder), "lines": array_of(line),
                "triangles": array_of(json!({})), "texts": array_of(json!({})),
                "models": array_of(json!({})),
            }));
            object(json!({
                "deletions": array_of(object(json!({"timestamp": time_schema(), "type": int, "id": string}))),
                "entities": array_of(entity),
            }))
        }
        LOOP_TIMING => object(json!({
            "service": string, "loop": string, "ticks": int, "overruns": int,
            "lateness_p50_ms": num, "lateness_p99_ms": num, "lateness_max_ms": num,
            "compute_p99_ms": num, "compute_max_ms": num,
        })),
        LINK_DELAYS => object(json!({
            "up": {"type": "boolean"}, "rtt_last_ms": num, "rtt_p50_ms": num,
            "one_way_local_to_remote_ms": num, "one_way_remote_to_local_ms": num,
            "clock_offset_ms": num, "loss_ppm": int,
        })),
        ONE_WAY_DELAY => object(json!({"direction": string, "index": int, "delay_ms": num})),
        COMMAND_SENT => object(json!({"index": int, "epoch": int, "v_cm_s": num,
                                      "omega_rad_s": num, "issue_ns": int})),
        FEEDBACK_RECEIVED => object(json!({
            "j": int, "epoch": int, "x_cm": num, "y_cm": num, "theta_rad": num,
            "ranges_cm": {"type": ["array", "null"], "items": num},
            "measured_ns": {"type": ["integer", "null"]}, "received_ns": int, "flags": int,
        })),
        STOP_EVENT => object(json!({
            "event": {"type": "string", "enum": ["sent", "resent", "acknowledged"]},
            "stop_id": int, "at_ns": int,
        })),
        CLOCK_EXCHANGE => {
            let opt = json!({"type": ["number", "null"]});
            object(json!({
                "t1_ns": int, "t2_ns": int, "t3_ns": int, "t4_ns": int, "rtt_ms": num,
                "offset_ms": opt, "local_to_remote_ms": opt, "remote_to_local_ms": opt,
            }))
        }
        OPERATOR_EVENT => object(json!({
            "kind": {"type": "string", "enum": ["phase", "link", "notice", "resync", "stop-sent",
                                                "stop-acknowledged"]},
            "id": int, "t_ns": int, "link_phase": string, "run_phase": string, "driver": string,
            "up": {"type": "boolean"}, "reason": string, "index": int, "epoch": int,
            "detail": int, "stop_id": int, "pose": object(json!({
                "x": num, "y": num, "theta": num})),
        })),
        SITE_RECORDER_STATS => {
            let counts = object(json!({
                "steps": int, "commands": int, "stops_sent": int, "stops_acknowledged": int,
                "feedback": int, "clock_exchanges": int, "events": int,
            }));
            object(json!({
                "final": {"type": "boolean"}, "snapshots": int, "snapshots_skipped": int,
                "snapshots_missing": int, "events_lost": int, "waiting": int,
                "written": counts, "write_errors": int,
                "live": object(json!({"clients_served": int, "refused": int,
                                      "frames_dropped": int, "bad_requests": int})),
            }))
        }
        _ => return None,
    };
    Some(titled(name, s))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every key of `v` is a property of `schema`, recursively through objects and arrays.
    fn conforms(v: &Value, schema: &Value, path: &str) {
        match v {
            Value::Object(m) => {
                let props = schema["properties"].as_object();
                for (k, x) in m {
                    let p = props
                        .and_then(|p| p.get(k))
                        .unwrap_or_else(|| panic!("{path}.{k} is not in the schema"));
                    conforms(x, p, &format!("{path}.{k}"));
                }
            }
            Value::Array(a) => {
                for x in a {
                    conforms(x, &schema["items"], &format!("{path}[]"));
                }
            }
            _ => {}
        }
    }

    #[test]
    fn every_view_conforms_to_its_schema() {
        let map = Map::builder(300.0, 150.0)
            .rect(10.0, 10.0, 20.0, 30.0)
            .circle(100.0, 50.0, 5.0)
            .segment(0.0, 75.0, 50.0, 75.0)
            .build()
            .unwrap();
        let p = Pose::new(30.0, 40.0, 1.0);
        let mut l = ipc_types::LoopStatV1::default();
        l.set_name("control");
        let cases = [
            (POSE_IN_FRAME, pose_in_frame(5, p)),
            (FRAME_TRANSFORM, frame_transform(5, FRAME_ROBOT, p)),
            (SCENE_UPDATE, map_scene(0, "map", &map)),
            (SCENE_UPDATE, cells_scene(0, &[(3, 4)], 10.0)),
            (LOOP_TIMING, loop_timing("control", &l)),
            (LINK_DELAYS, link_delays(&ipc_types::LinkStateV2::default())),
            (
                ONE_WAY_DELAY,
                one_way_delay("remote_to_local", 3, 1_500_000),
            ),
            (COMMAND_SENT, command_sent(1, 0, 10.0, 0.5, 400_000_000)),
            (
                FEEDBACK_RECEIVED,
                feedback_received(
                    &FeedbackFields {
                        j: 1,
                        epoch: 0,
                        pose: p,
                        ranges_cm: Some([40.0; 5]),
                        flags: 0,
                    },
                    None,
                    9,
                ),
            ),
            (STOP_EVENT, stop_event("sent", 1, 5)),
            (CLOCK_EXCHANGE, clock_exchange([1, 2, 3, 4], 2, Some(1))),
        ];
        for (name, v) in &cases {
            conforms(v, &schema(name).unwrap(), name);
        }
        assert_eq!(schema("foxglove.Nothing"), None);
    }

    #[test]
    fn poses_are_metres_and_quaternions_about_z() {
        let v = pose_in_frame(1_500_000_001, Pose::new(150.0, -20.0, std::f64::consts::PI));
        assert_eq!(v["timestamp"], json!({"sec": 1, "nsec": 500_000_001}));
        assert_eq!(v["pose"]["position"]["x"], json!(1.5));
        assert_eq!(v["pose"]["position"]["y"], json!(-0.2));
        let q = &v["pose"]["orientation"];
        assert!((q["z"].as_f64().unwrap() - 1.0).abs() < 1e-12);
        assert!(q["w"].as_f64().unwrap().abs() < 1e-12);
        let scene = cells_scene(0, &[(0, 0), (2, 1)], 10.0);
        let cubes = &scene["entities"][0]["cubes"];
        assert_eq!(cubes.as_array().unwrap().len(), 2);
        assert_eq!(cubes[1]["pose"]["position"]["x"], json!(0.25));
        assert_eq!(cubes[1]["pose"]["position"]["y"], json!(0.15));
    }
}
