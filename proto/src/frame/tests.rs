//! Tests of the frame types and their JSON form.

use super::*;

fn parse(s: &str) -> Result<Frame, FieldError> {
    Frame::from_json(s)
}

#[test]
fn a_frame_without_t_is_stamped_only_when_asked() {
    let line = r#"{"type":"range","tag":"R1","anchor":"A1","distance_m":3.21}"#;
    assert_eq!(Frame::from_json(line), Err(FieldError::Missing("t")));
    let (f, stamped) = Frame::from_json_or_stamp(line, 1_700_000_000.25).unwrap();
    assert!(stamped);
    assert_eq!(f.t, 1_700_000_000.25);
    let with_t = r#"{"type":"range","t":5,"tag":"R1","anchor":"A1","distance_m":3.21}"#;
    let (f, stamped) = Frame::from_json_or_stamp(with_t, 1_700_000_000.25).unwrap();
    assert!(!stamped);
    assert_eq!(f.t, 5.0);
    // The stamp is validated like any t.
    assert!(matches!(
        Frame::from_json_or_stamp(line, f64::NAN),
        Err(FieldError::Value { field: "t", .. })
    ));
}

#[test]
fn parses_every_design_example() {
    let toa =
        parse(r#"{"type":"toa","t":1.5,"tag":"M1","anchor":"U1","tof_s":0.00812,"temp_c":21.0}"#)
            .unwrap();
    assert_eq!(toa.t, 1.5);
    assert_eq!(toa.tag.as_str(), "M1");
    assert_eq!(
        toa.body,
        Body::Toa {
            anchor: AnchorId::new("U1").unwrap(),
            tof_s: 0.00812,
            temp_c: Some(21.0)
        }
    );
    let twr = parse(r#"{"type":"twr","t":2,"tag":"R1","anchor":"A1","round_a_s":0.001,"reply_a_s":0.0005,"round_b_s":0.0007,"reply_b_s":0.0008}"#).unwrap();
    assert!(
        matches!(twr.body, Body::Twr { round_a_s, reply_b_s, .. } if round_a_s == 0.001 && reply_b_s == 0.0008)
    );
    let range =
        parse(r#"{"type":"range","t":3,"tag":"R1","anchor":"A1","distance_m":3.21}"#).unwrap();
    assert!(matches!(range.body, Body::Range { distance_m, .. } if distance_m == 3.21));
    let odom = parse(r#"{"type":"odom","t":4,"tag":"R1","dx_m":0.02,"dy_m":-0.01}"#).unwrap();
    assert_eq!(
        odom.body,
        Body::Odom(Odometry::Displacement {
            dx_m: 0.02,
            dy_m: -0.01,
            dz_m: None
        })
    );
    let vel = parse(
        r#"{"type":"odom","t":5,"tag":"M1","speed_mps":0.25,"heading_rad":1.57,"gateway":"G1"}"#,
    )
    .unwrap();
    assert_eq!(
        vel.body,
        Body::Odom(Odometry::Velocity {
            speed_mps: 0.25,
            heading_rad: 1.57
        })
    );
    assert_eq!(vel.gateway.unwrap().as_str(), "G1");
}

#[test]
fn unknown_fields_are_ignored() {
    let f = parse(r#"{"x":[1,{"a":2}],"type":"range","t":3,"tag":"R1","anchor":"A1","distance_m":1,"rssi":-70}"#).unwrap();
    assert_eq!(f.anchor().unwrap().as_str(), "A1");
}

#[test]
fn errors_name_the_field() {
    let cases = [
        (r#"{"t":1,"tag":"R1"}"#, FieldError::Missing("type")),
        (
            r#"{"type":"range","t":1,"tag":"R1","anchor":"A1"}"#,
            FieldError::Missing("distance_m"),
        ),
        (
            r#"{"type":"range","t":"1","tag":"R1","anchor":"A1","distance_m":1}"#,
            FieldError::Type {
                field: "t",
                expected: "a number",
                found: "a string",
            },
        ),
        (
            r#"{"type":"range","t":1,"tag":7,"anchor":"A1","distance_m":1}"#,
            FieldError::Type {
                field: "tag",
                expected: "a string",
                found: "a number",
            },
        ),
        (
            r#"{"type":"range","t":1,"t":2,"tag":"R","anchor":"A1","distance_m":1}"#,
            FieldError::Duplicate("t"),
        ),
    ];
    for (text, want) in cases {
        assert_eq!(parse(text).unwrap_err(), want, "{text}");
    }
    let e = parse(r#"{"type":"toa","t":1,"tag":"M 1","anchor":"U1","tof_s":0.01}"#).unwrap_err();
    assert_eq!(e.field(), Some("tag"));
    let e = parse(r#"{"type":"toa","t":1,"tag":"M1","anchor":"U1","tof_s":-0.01}"#).unwrap_err();
    assert_eq!(e.field(), Some("tof_s"));
    let e = parse(r#"{"type":"fly","t":1,"tag":"M1"}"#).unwrap_err();
    assert_eq!(e.field(), Some("type"));
    let e = parse(r#"{"type":"odom","t":1,"tag":"M1","dx_m":1}"#).unwrap_err();
    assert_eq!(e, FieldError::Missing("dy_m"));
    let e =
        parse(r#"{"type":"range","t":1e12,"tag":"R","anchor":"A1","distance_m":1}"#).unwrap_err();
    assert_eq!(e.field(), Some("t"));
    assert!(matches!(parse("[1,2]"), Err(FieldError::Json(_))));
    assert!(matches!(
        parse(r#"{"type":"range"} x"#),
        Err(FieldError::Json(_))
    ));
}

#[test]
fn reader_numbers_lines_and_continues() {
    let text = "\n{\"type\":\"range\",\"t\":1,\"tag\":\"R\",\"anchor\":\"A\",\"distance_m\":1}\nnot json\n{\"type\":\"range\",\"t\":2,\"tag\":\"R\",\"anchor\":\"A\"}\n";
    let out: Vec<_> = FrameReader::new(text.as_bytes()).collect();
    assert_eq!(out.len(), 3);
    assert!(out[0].is_ok());
    let e1 = out[1].as_ref().unwrap_err().to_string();
    assert!(e1.starts_with("line 3: invalid JSON"), "{e1}");
    let e2 = out[2].as_ref().unwrap_err().to_string();
    assert_eq!(e2, "line 4: missing field `distance_m`");
}

#[test]
fn escaped_strings_are_decoded() {
    let f =
        parse(r#"{"type":"range","t":1,"tag":"R\u0031","anchor":"A1","distance_m":1}"#).unwrap();
    assert_eq!(f.tag.as_str(), "R1");
}

mod prop {
    use super::*;
    use crate::testing::frame;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn arbitrary_text_never_panics(s in ".{0,200}") {
            let _ = Frame::from_json(&s);
        }

        #[test]
        fn json_shaped_text_never_panics(
            s in r#"\{("(type|t|tag|anchor|tof_s|dx_m|dy_m|speed_mps|distance_m)":(-?[0-9.e]{1,8}|"[a-z0-9 ]{0,5}"|null|\[\]|true),?){0,6}\}"#
        ) {
            let _ = Frame::from_json(&s);
        }

        #[test]
        fn to_json_then_parse_is_identity(f in frame()) {
            let text = f.to_json();
            let back = Frame::from_json(&text).unwrap();
            prop_assert_eq!(back, f);
        }
    }
}
