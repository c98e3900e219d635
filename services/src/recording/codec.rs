//! The JSON form of every bus message, as recordings and the live Foxglove server carry it:
//! one object per message with the common header and every field under its Rust name
//! (`_pad` left out), fixed strings as strings, and a JSON Schema per message type named
//! after its iceoryx2 type (`yonder.v1.VisionPose` for `yonder::v1::VisionPose`).
//!
//! The encoding is lossless: numbers are written exactly (serde_json prints the shortest
//! `f64` that reads back to the same bits; `u64` and `i64` as integers), the non-finite
//! floats the obstacle guard uses (`forward_cap_cm_s = ∞`) as the strings `"Infinity"`,
//! `"-Infinity"` and `"NaN"`. [`BusJson::from_json`] reads it back to the identical struct,
//! which is what `yonder replay` publishes; any missing, extra-typed or out-of-range field is
//! an error naming it, so a damaged recording never reaches the bus as a message.
//!
//! Each field is declared once, in `bus_json!`, with its kind: a number, a fixed string, a
//! robot-clock stamp (which [`BusJson::shift_stamps`] moves when a recording is replayed at
//! another time), or a nested record.
//!
//! This module must never do I/O: it converts values.

use ipc_types::*;
use serde_json::{Map, Value, json};

/// Why a JSON message could not be read back.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The message is not valid JSON.
    #[error("not JSON: {0}")]
    Syntax(String),
    /// A field is missing.
    #[error("{schema}: field `{field}` is missing")]
    Missing {
        /// The schema (message type).
        schema: &'static str,
        /// The field path.
        field: String,
    },
    /// A field has the wrong type or is out of its type's range.
    #[error("{schema}: field `{field}` = {value}: {rule}")]
    Invalid {
        /// The schema (message type).
        schema: &'static str,
        /// The field path.
        field: String,
        /// The value found (JSON, cut to 64 characters).
        value: String,
        /// What it must be.
        rule: &'static str,
    },
}

/// A value inside a message: how it is written, read back and described.
pub trait JsonField: Sized {
    /// The JSON value.
    fn to_json(&self) -> Value;
    /// Reads `v` into `self`; `Err(rule)` when it does not fit.
    fn set_from_json(&mut self, v: &Value) -> Result<(), FieldError>;
    /// The JSON Schema of the value.
    fn schema() -> Value;
}

/// A field that did not decode: where (path below the field) and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    /// Path inside the field (`[3]`, `.name`), empty for the field itself.
    pub path: String,
    /// The offending value, or empty when missing.
    pub value: Option<String>,
    /// What it must be.
    pub rule: &'static str,
}

impl FieldError {
    fn invalid(v: &Value, rule: &'static str) -> Self {
        let mut value = v.to_string();
        if value.len() > 64 {
            let mut cut = 64;
            while !value.is_char_boundary(cut) {
                cut -= 1;
            }
            value.truncate(cut);
            value.push('…');
        }
        Self {
            path: String::new(),
            value: Some(value),
            rule,
        }
    }

    fn missing(path: String) -> Self {
        Self {
            path,
            value: None,
            rule: "missing",
        }
    }

    fn under(mut self, prefix: &str) -> Self {
        self.path.insert_str(0, prefix);
        self
    }
}

macro_rules! int_field {
    ($($t:ty),*) => {$(
        impl JsonField for $t {
            fn to_json(&self) -> Value {
                json!(*self)
            }
            fn set_from_json(&mut self, v: &Value) -> Result<(), FieldError> {
                let parsed = if <$t>::MIN == 0 as $t {
                    v.as_u64().and_then(|x| <$t>::try_from(x).ok())
                } else {
                    v.as_i64().and_then(|x| <$t>::try_from(x).ok())
                };
                *self = parsed.ok_or_else(|| {
                    FieldError::invalid(v, concat!("must be an integer that fits ", stringify!($t)))
                })?;
                Ok(())
            }
            fn schema() -> Value {
                json!({"type": "integer"})
            }
        }
    )*};
}
int_field!(u8, u16, u32, u64, i64);

impl JsonField for f64 {
    fn to_json(&self) -> Value {
        if self.is_finite() {
            json!(*self)
        } else if self.is_nan() {
            json!("NaN")
        } else if *self > 0.0 {
            json!("Infinity")
        } else {
            json!("-Infinity")
        }
    }
    fn set_from_json(&mut self, v: &Value) -> Result<(), FieldError> {
        *self = match v {
            Value::Number(n) => n.as_f64(),
            Value::String(s) if s == "Infinity" => Some(f64::INFINITY),
            Value::String(s) if s == "-Infinity" => Some(f64::NEG_INFINITY),
            Value::String(s) if s == "NaN" => Some(f64::NAN),
            _ => None,
        }
        .ok_or_else(|| {
            FieldError::invalid(
                v,
                "must be a number, \"Infinity\", \"-Infinity\" or \"NaN\"",
            )
        })?;
        Ok(())
    }
    fn schema() -> Value {
        json!({"type": ["number", "string"]})
    }
}

impl<T: JsonField, const N: usize> JsonField for [T; N] {
    fn to_json(&self) -> Value {
        Value::Array(self.iter().map(JsonField::to_json).collect())
    }
    fn set_from_json(&mut self, v: &Value) -> Result<(), FieldError> {
        let items = match v.as_array() {
            Some(a) if a.len() == N => a,
            _ => {
                return Err(FieldError::invalid(
                    v,
                    "must be an array of the message's length",
                ));
            }
        };
        for (i, (slot, item)) in self.iter_mut().zip(items).enumerate() {
            slot.set_from_json(item)
                .map_err(|e| e.under(&format!("[{i}]")))?;
        }
        Ok(())
    }
    fn schema() -> Value {
        json!({"type": "array", "items": T::schema(), "minItems": N, "maxItems": N})
    }
}

/// A NUL-padded fixed string field (`HealthV1::service`, …) as a JSON string.
fn text_to_json<const N: usize>(b: &[u8; N]) -> Value {
    Value::String(read_fixed_str(b).to_owned())
}

fn text_from_json<const N: usize>(dst: &mut [u8; N], v: &Value) -> Result<(), FieldError> {
    match v.as_str() {
        Some(s) if s.len() <= N && !s.contains('\0') => {
            write_fixed_str(dst, s);
            Ok(())
        }
        _ => Err(FieldError::invalid(
            v,
            "must be a string without NUL that fits the message's fixed size",
        )),
    }
}

fn text_schema<const N: usize>(_: &[u8; N]) -> Value {
    json!({"type": "string", "maxLength": N})
}

fn schema_of<T: JsonField>(_: &T) -> Value {
    T::schema()
}

/// Moves a robot-clock stamp; 0 means "none" and stays 0.
fn shift_u64(v: &mut u64, delta_ns: i64) {
    if *v != 0 {
        *v = stamp_u64(stamp_i64(*v).saturating_add(delta_ns));
    }
}

fn shift_i64(v: &mut i64, delta_ns: i64) {
    if *v != 0 {
        *v = v.saturating_add(delta_ns);
    }
}

/// Reads `obj[name]` into `slot`.
fn field<T>(
    obj: &Map<String, Value>,
    name: &str,
    slot: &mut T,
    set: impl FnOnce(&mut T, &Value) -> Result<(), FieldError>,
) -> Result<(), FieldError> {
    let v = obj
        .get(name)
        .ok_or_else(|| FieldError::missing(name.to_owned()))?;
    set(slot, v).map_err(|e| e.under(name))
}

fn as_object(v: &Value) -> Result<&Map<String, Value>, FieldError> {
    v.as_object()
        .ok_or_else(|| FieldError::invalid(v, "must be an object"))
}

macro_rules! kind_to_json {
    (num, $e:expr) => {
        JsonField::to_json($e)
    };
    (stamp, $e:expr) => {
        JsonField::to_json($e)
    };
    (istamp, $e:expr) => {
        JsonField::to_json($e)
    };
    (text, $e:expr) => {
        text_to_json($e)
    };
}
macro_rules! kind_set {
    (num) => {
        |s: &mut _, v: &Value| JsonField::set_from_json(s, v)
    };
    (stamp) => {
        |s: &mut _, v: &Value| JsonField::set_from_json(s, v)
    };
    (istamp) => {
        |s: &mut _, v: &Value| JsonField::set_from_json(s, v)
    };
    (text) => {
        |s: &mut _, v: &Value| text_from_json(s, v)
    };
}
macro_rules! kind_schema {
    (num, $e:expr) => {
        schema_of($e)
    };
    (stamp, $e:expr) => {{
        let mut s = schema_of($e);
        s["description"] = json!("robot CLOCK_MONOTONIC ns");
        s
    }};
    (istamp, $e:expr) => {{
        let mut s = schema_of($e);
        s["description"] = json!("robot CLOCK_MONOTONIC ns (estimate, may be negative)");
        s
    }};
    (text, $e:expr) => {
        text_schema($e)
    };
}
macro_rules! kind_shift {
    (stamp, $e:expr, $d:expr) => {
        shift_u64($e, $d)
    };
    (istamp, $e:expr, $d:expr) => {
        shift_i64($e, $d)
    };
    ($other:ident, $e:expr, $d:expr) => {};
}

/// Declares the JSON form of a record nested in a message (no header).
macro_rules! nested_json {
    ($ty:ty { $( $f:ident : $kind:ident ),* $(,)? }) => {
        impl JsonField for $ty {
            fn to_json(&self) -> Value {
                let mut m = Map::new();
                $( m.insert(stringify!($f).to_owned(), kind_to_json!($kind, &self.$f)); )*
                Value::Object(m)
            }
            fn set_from_json(&mut self, v: &Value) -> Result<(), FieldError> {
                let obj = as_object(v)?;
                $( field(obj, stringify!($f), &mut self.$f, kind_set!($kind)).map_err(|e| e.under("."))?; )*
                Ok(())
            }
            fn schema() -> Value {
                let d = <$ty>::default();
                let mut props = Map::new();
                $( props.insert(stringify!($f).to_owned(), kind_schema!($kind, &d.$f)); )*
                json!({"type": "object", "properties": props,
                       "required": [$(stringify!($f)),*]})
            }
        }
    };
}

/// A bus message's JSON form: see the module documentation.
pub trait BusJson: HasHeader + Default {
    /// The schema name: the iceoryx2 type name with `.` for `::`.
    const SCHEMA_NAME: &'static str;
    /// The message as JSON.
    fn to_json(&self) -> Value;
    /// The message back from JSON (header included).
    fn from_json(v: &Value) -> Result<Self, DecodeError>;
    /// The JSON Schema of [`BusJson::to_json`]'s output.
    fn json_schema() -> Value;
    /// Moves every robot-clock stamp the message carries (header included) by `delta_ns`;
    /// 0 stays 0 ("none").
    fn shift_stamps(&mut self, delta_ns: i64);

    /// [`BusJson::to_json`] as bytes.
    fn to_json_bytes(&self) -> Vec<u8> {
        // A Value of numbers, strings, arrays and objects always serialises.
        serde_json::to_vec(&self.to_json()).unwrap_or_default()
    }

    /// [`BusJson::from_json`] from bytes.
    fn from_json_bytes(bytes: &[u8]) -> Result<Self, DecodeError> {
        let v: Value =
            serde_json::from_slice(bytes).map_err(|e| DecodeError::Syntax(e.to_string()))?;
        Self::from_json(&v)
    }
}

nested_json!(Header {
    seq: num,
    publish_ns: stamp,
    origin_ns: stamp,
});

macro_rules! bus_json {
    ($ty:ty = $schema:literal { $( $f:ident : $kind:ident ),* $(,)? }) => {
        impl BusJson for $ty {
            const SCHEMA_NAME: &'static str = $schema;
            fn to_json(&self) -> Value {
                let mut m = Map::new();
                m.insert("header".to_owned(), JsonField::to_json(&self.header));
                $( m.insert(stringify!($f).to_owned(), kind_to_json!($kind, &self.$f)); )*
                Value::Object(m)
            }
            fn from_json(v: &Value) -> Result<Self, DecodeError> {
                let to_error = |e: FieldError| match e.value {
                    None => DecodeError::Missing { schema: $schema, field: e.path },
                    Some(value) => DecodeError::Invalid {
                        schema: $schema,
                        field: e.path,
                        value,
                        rule: e.rule,
                    },
                };
                let mut out = <$ty>::default();
                let obj = as_object(v).map_err(to_error)?;
                field(obj, "header", &mut out.header, |s, v| s.set_from_json(v))
                    .map_err(to_error)?;
                $( field(obj, stringify!($f), &mut out.$f, kind_set!($kind)).map_err(to_error)?; )*
                Ok(out)
            }
            fn json_schema() -> Value {
                let d = <$ty>::default();
                let mut props = Map::new();
                props.insert("header".to_owned(), Header::schema());
                $( props.insert(stringify!($f).to_owned(), kind_schema!($kind, &d.$f)); )*
                json!({
                    "$schema": "https://json-schema.org/draft/2020-12/schema",
                    "title": $schema,
                    "type": "object",
                    "properties": props,
                    "required": ["header", $(stringify!($f)),*],
                })
            }
            fn shift_stamps(&mut self, delta_ns: i64) {
                shift_u64(&mut self.header.publish_ns, delta_ns);
                shift_u64(&mut self.header.origin_ns, delta_ns);
                $( kind_shift!($kind, &mut self.$f, delta_ns); )*
                let _ = delta_ns;
            }
        }
    };
}

bus_json!(VisionPoseV1 = "yonder.v1.VisionPose" {
    x_cm: num, y_cm: num, theta_rad: num, frame: num, capture_ns: stamp, quality: num,
});
bus_json!(RobotRangesV1 = "yonder.v1.RobotRanges" { ranges_cm: num, status: num });
bus_json!(WheelCmdV2 = "yonder.v2.WheelCmd" {
    v_cm_s: num, omega_rad_s: num, left_cm_s: num, right_cm_s: num, pose_origin_ns: stamp,
    tick: num, pose_x_cm: num, pose_y_cm: num, pose_theta_rad: num, forward_cap_cm_s: num,
    flags: num, epoch: num, active_index: num, started_first: num, started_count: num,
    resync_reason: num, stop_ack: num,
});
bus_json!(OperatorCommandV2 = "yonder.v2.OperatorCommand" {
    // operator_send_ns is on the operator PC's clock: a replay moves it with the rest, so
    // that the robot-clock estimate issue_ns = send − offset keeps its meaning.
    operator_send_ns: stamp, arrival_ns: stamp, issue_ns: istamp, v_cm_s: num,
    omega_rad_s: num, session: num, epoch: num, index: num, flags: num, stop_id: num,
    after_stop: num, kind: num,
});
bus_json!(FilterCommandV2 = "yonder.v2.FilterCommand" {
    emit_ns: stamp, issue_ns: istamp, v_cm_s: num, omega_rad_s: num, index: num, epoch: num,
    backlog: num, stop_id: num, after_stop: num, catch_up: num, kind: num,
});
bus_json!(RemoteFeedbackV2 = "yonder.v2.RemoteFeedback" {
    pose_ns: stamp, x_cm: num, y_cm: num, theta_rad: num, ranges_cm: num, index: num,
    epoch: num, flags: num, resync_reason: num, stop_ack: num,
});
nested_json!(LoopStatV1 {
    name: text,
    ticks: num,
    overruns: num,
    lateness_p50_ns: num,
    lateness_p99_ns: num,
    lateness_p999_ns: num,
    lateness_max_ns: num,
    compute_p50_ns: num,
    compute_p99_ns: num,
    compute_max_ns: num,
});
nested_json!(TopicStatV1 {
    topic: text,
    count: num,
    rate_mhz: num,
    latency_p50_ns: num,
    latency_p99_ns: num,
    latency_p999_ns: num,
    latency_max_ns: num,
    age_p50_ns: num,
    age_p99_ns: num,
    age_max_ns: num,
    lost: num,
    gaps: num,
    publisher_changes: num,
    errors: num,
    role: num,
});
bus_json!(HealthV1 = "yonder.v1.Health" {
    service: text, uptime_ns: num, rss_kb: num, errors: num, warnings: num, counters: num,
    pid: num, restarts: num, state: num, loop_count: num, topic_count: num, loops: num,
    topics: num,
});
nested_json!(LinkPeerV2 {
    name: text,
    addr_ip: num,
    connected_since_ns: num,
    last_rx_ns: num,
    accepted: num,
    rtt_ns: num,
    fingerprint: num,
    addr_port: num,
    driving: num,
});
bus_json!(LinkStateV2 = "yonder.v2.LinkState" {
    rtt_p50_ns: num, rtt_last_ns: num, clock_offset_ns: num, one_way_local_to_remote_ns: num,
    one_way_remote_to_local_ns: num, last_rx_ns: stamp, reordered: num, dropped: num,
    queue_full: num, handshakes: num, cookie_replies: num, peers: num, loss_ppm: num, up: num,
    peer_count: num,
});

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip<T: BusJson + PartialEq + core::fmt::Debug>(m: T) {
        let bytes = m.to_json_bytes();
        let back = T::from_json_bytes(&bytes).unwrap();
        assert_eq!(back, m, "{}", String::from_utf8_lossy(&bytes));
        // Every property the schema names is in the message and vice versa.
        let schema = T::json_schema();
        let v: Value = serde_json::from_slice(&bytes).unwrap();
        let props: Vec<&String> = schema["properties"].as_object().unwrap().keys().collect();
        let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
        assert_eq!(props, keys, "{}", T::SCHEMA_NAME);
        assert_eq!(
            T::SCHEMA_NAME.replace('.', "::"),
            T::TYPE_NAME,
            "schema name follows the iceoryx2 type name"
        );
    }

    fn header() -> Header {
        Header {
            seq: 41,
            publish_ns: 123_456_789_012_345,
            origin_ns: 123_456_000_000_000,
        }
    }

    #[test]
    fn every_message_round_trips_bit_for_bit() {
        round_trip(VisionPoseV1 {
            header: header(),
            x_cm: 0.1 + 0.2,
            y_cm: -1e-300,
            theta_rad: std::f64::consts::PI,
            frame: u64::MAX,
            capture_ns: 9,
            quality: 255,
            _pad: [0; 7],
        });
        round_trip(RobotRangesV1 {
            header: header(),
            ranges_cm: [1.5, 2.0, 40.0, f64::MAX, 0.0],
            status: RobotRangesV1::STALE,
            _pad: 0,
        });
        round_trip(WheelCmdV2 {
            header: header(),
            forward_cap_cm_s: f64::INFINITY,
            v_cm_s: -3.25,
            flags: WheelCmdV2::ACTIVE | WheelCmdV2::RESYNC,
            epoch: u64::MAX,
            ..WheelCmdV2::default()
        });
        round_trip(OperatorCommandV2 {
            header: header(),
            issue_ns: -5,
            index: 7,
            kind: CommandKind::Command as u8,
            ..OperatorCommandV2::default()
        });
        round_trip(FilterCommandV2 {
            header: header(),
            issue_ns: i64::MIN,
            backlog: 3,
            ..FilterCommandV2::default()
        });
        round_trip(RemoteFeedbackV2 {
            header: header(),
            ranges_cm: [40.0; RANGE_SENSORS],
            ..RemoteFeedbackV2::default()
        });
        let mut h = HealthV1 {
            header: header(),
            counters: [1, 2, 3, u64::MAX],
            loop_count: 1,
            topic_count: 1,
            ..HealthV1::default()
        };
        h.set_service("supervisor-feed");
        h.loops[0].set_name("control");
        h.topics[0].set_topic("vision/pose");
        h.topics[0].lost = 12;
        round_trip(h);
        round_trip(LinkStateV2 {
            header: header(),
            clock_offset_ns: -77,
            dropped: std::array::from_fn(|i| i as u64 + 1),
            up: 1,
            ..LinkStateV2::default()
        });
    }

    #[test]
    fn nan_round_trips_as_nan() {
        let m = WheelCmdV2 {
            v_cm_s: f64::NAN,
            forward_cap_cm_s: f64::NEG_INFINITY,
            ..WheelCmdV2::default()
        };
        let back = WheelCmdV2::from_json_bytes(&m.to_json_bytes()).unwrap();
        assert!(back.v_cm_s.is_nan());
        assert_eq!(back.forward_cap_cm_s, f64::NEG_INFINITY);
    }

    #[test]
    fn damaged_messages_are_refused_naming_the_field() {
        let good = VisionPoseV1::default().to_json();
        let mut v = good.clone();
        v.as_object_mut().unwrap().remove("x_cm");
        assert_eq!(
            VisionPoseV1::from_json(&v).unwrap_err().to_string(),
            "yonder.v1.VisionPose: field `x_cm` is missing"
        );
        let mut v = good.clone();
        v["quality"] = json!(256);
        assert_eq!(
            VisionPoseV1::from_json(&v).unwrap_err().to_string(),
            "yonder.v1.VisionPose: field `quality` = 256: must be an integer that fits u8"
        );
        let mut v = good.clone();
        v["header"]["seq"] = json!(-1);
        let e = VisionPoseV1::from_json(&v).unwrap_err().to_string();
        assert!(e.contains("field `header.seq` = -1"), "{e}");
        let mut v = RobotRangesV1::default().to_json();
        v["ranges_cm"] = json!([1.0, 2.0]);
        let e = RobotRangesV1::from_json(&v).unwrap_err().to_string();
        assert!(
            e.contains("`ranges_cm` = [1.0,2.0]: must be an array"),
            "{e}"
        );
        let mut v = RobotRangesV1::default().to_json();
        v["ranges_cm"][3] = json!("far");
        let e = RobotRangesV1::from_json(&v).unwrap_err().to_string();
        assert!(e.contains("`ranges_cm[3]` = \"far\""), "{e}");
        let mut v = HealthV1::default().to_json();
        v["service"] = json!("x".repeat(33));
        let e = HealthV1::from_json(&v).unwrap_err().to_string();
        assert!(e.contains("`service`") && !e.contains('…'), "{e}");
        let mut v = HealthV1::default().to_json();
        v["loops"][1]["name"] = json!(7);
        let e = HealthV1::from_json(&v).unwrap_err().to_string();
        assert!(e.contains("`loops[1].name` = 7"), "{e}");
        assert!(matches!(
            VisionPoseV1::from_json_bytes(b"{\"header\":"),
            Err(DecodeError::Syntax(_))
        ));
        assert!(VisionPoseV1::from_json(&json!([1, 2])).is_err());
    }

    #[test]
    fn shifting_moves_robot_stamps_only_and_keeps_none() {
        let mut c = OperatorCommandV2 {
            header: header(),
            arrival_ns: 1_000,
            issue_ns: -10,
            operator_send_ns: 0,
            index: 5,
            ..OperatorCommandV2::default()
        };
        c.shift_stamps(500);
        assert_eq!(c.header.publish_ns, header().publish_ns + 500);
        assert_eq!(
            (c.arrival_ns, c.issue_ns, c.operator_send_ns),
            (1_500, 490, 0)
        );
        assert_eq!(c.index, 5);
        let mut l = LinkStateV2 {
            rtt_p50_ns: 80,
            last_rx_ns: 10,
            ..LinkStateV2::default()
        };
        l.shift_stamps(5);
        assert_eq!(
            (l.rtt_p50_ns, l.last_rx_ns),
            (80, 15),
            "a duration is not a stamp"
        );
    }
}
