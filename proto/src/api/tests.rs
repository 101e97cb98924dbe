//! Round trips of the API types through their JSON forms, with real `belfryd replay` lines.

use serde::Serialize;
use serde_json::{Value, json};

use super::*;
use crate::AnchorId;

/// Lines of `belfryd replay` output (the tracker's `Estimate` serialised), copied verbatim:
/// css-floor (scale factor), ceiling-room (snapshot acquisition in 3-D), ultrasonic-room
/// (a range replaced as NLOS), css-floor with the constant-velocity model (velocity).
const REPLAY_LINES: [&str; 4] = [
    r#"{"tag":"R1","t":1767225600.0,"x":1.7886596059085278,"y":2.145364932611451,"z":0.0,"cov":[0.3078049269179422,-0.05086033673001726,0.0,0.3078049269179422,0.0,0.0],"status":"ok","scale_factor":0.8854798568497757,"ranges":[{"anchor":"A1","measured_m":2.89315703291704,"used_m":2.5618322753513025,"fate":"used"},{"anchor":"A2","measured_m":8.957944581867652,"used_m":7.932079486020393,"fate":"used"},{"anchor":"A3","measured_m":10.715948406015317,"used_m":9.488756460568025,"fate":"used"},{"anchor":"A4","measured_m":8.181428025106923,"used_m":7.244489716498421,"fate":"used"}]}"#,
    r#"{"tag":"M1","t":1767225600.014234,"x":1.50383326853968,"y":1.5041491309149484,"z":0.7872772502760148,"cov":[4.0,0.0,0.0,4.0,0.0,4.0],"status":"ok","snapshot":true,"ranges":[{"anchor":"U1","measured_m":2.628311667402079,"used_m":2.628311667402079,"fate":"used"},{"anchor":"U2","measured_m":4.678336947458903,"used_m":4.678336947458903,"fate":"used"},{"anchor":"U3","measured_m":6.067155805501584,"used_m":6.067155805501584,"fate":"used"},{"anchor":"U4","measured_m":4.677999154399204,"used_m":4.677999154399204,"fate":"used"}]}"#,
    r#"{"tag":"M1","t":1767225601.4,"x":0.8745318985880928,"y":0.804075151246332,"z":0.2,"cov":[0.00011909632617097712,3.7663083612219527e-6,0.0,0.00013549066190477545,0.0,0.0],"status":"ok","ranges":[{"anchor":"B1","measured_m":2.0867643659129747,"used_m":2.0867643659129747,"fate":"used"},{"anchor":"B2","measured_m":2.467025674657565,"used_m":2.467025674657565,"fate":"used"},{"anchor":"B3","measured_m":4.718490400071867,"used_m":3.6050757061512817,"fate":"replaced_nlos"}]}"#,
    r#"{"tag":"R1","t":1767225602.0,"x":3.009850124358771,"y":2.2357365800340827,"z":0.0,"cov":[0.08528471486266784,-0.013619207884234104,0.0,0.08989066707469667,0.0,0.0],"velocity":[0.2936898270281845,0.003906631790316657,0.0],"status":"ok","scale_factor":0.847346724484555,"ranges":[{"anchor":"A1","measured_m":4.394445895864515,"used_m":3.7236193357853926,"fate":"used"},{"anchor":"A2","measured_m":7.739873496824225,"used_m":6.558356455458825,"fate":"used"},{"anchor":"A3","measured_m":11.581648067474935,"used_m":9.813671554107762,"fate":"used"},{"anchor":"A4","measured_m":7.292079420216046,"used_m":6.178919611401299,"fate":"used"}]}"#,
];

/// Deserialises `text` as `T`, serialises it again and checks that nothing was lost.
fn roundtrip<T>(text: &str) -> T
where
    T: serde::de::DeserializeOwned + Serialize,
{
    let v: T = serde_json::from_str(text).expect("parses");
    let back = serde_json::to_value(&v).expect("serialises");
    let orig: Value = serde_json::from_str(text).expect("is JSON");
    assert_eq!(back, orig, "round trip of {text}");
    v
}

#[test]
fn replay_lines_are_position_messages() {
    let msgs: Vec<Estimate> = REPLAY_LINES.iter().map(|l| roundtrip(l)).collect();
    assert_eq!(msgs[0].tag.as_str(), "R1");
    assert_eq!(msgs[0].status, Status::Ok);
    assert_eq!(msgs[0].scale_factor, Some(0.8854798568497757));
    assert!(!msgs[0].snapshot && msgs[0].velocity.is_none());
    assert_eq!(msgs[0].ranges[3].anchor.as_str(), "A4");
    assert_eq!(msgs[0].ranges[3].used_m, 7.244489716498421);
    assert!(msgs[1].snapshot);
    assert_eq!(msgs[2].ranges[2].fate, Fate::ReplacedNlos);
    assert_eq!(
        msgs[3].velocity,
        Some([0.2936898270281845, 0.003906631790316657, 0.0])
    );
    // Exactly equal, bit for bit (serde_json's float_roundtrip).
    assert_eq!(msgs[2].cov[1], 3.7663083612219527e-6);
}

#[test]
fn replay_lines_are_stream_positions() {
    for line in REPLAY_LINES {
        let m: StreamMessage = roundtrip(line);
        assert!(matches!(m, StreamMessage::Position(_)), "{line}");
    }
}

#[test]
fn the_lagged_notice_has_its_fixed_form() {
    let n = StreamNotice::Lagged { dropped: 12 };
    assert_eq!(
        serde_json::to_string(&n).unwrap(),
        r#"{"type":"lagged","dropped":12}"#
    );
    let m: StreamMessage = roundtrip(r#"{"type":"lagged","dropped":3}"#);
    assert_eq!(
        m,
        StreamMessage::Notice(StreamNotice::Lagged { dropped: 3 })
    );
}

#[test]
fn statuses_and_fates_have_snake_case_names() {
    for s in Status::ALL {
        assert_eq!(serde_json::to_value(s).unwrap(), json!(s.as_str()));
        assert_eq!(s.as_str().parse::<Status>(), Ok(s));
        assert_eq!(s.to_string(), s.as_str());
    }
    assert_eq!(
        "running".parse::<Status>(),
        Err(UnknownStatus("running".into()))
    );
    let fates: Vec<Fate> =
        serde_json::from_value(json!(["used", "replaced_nlos", "gated"])).unwrap();
    assert_eq!(fates, [Fate::Used, Fate::ReplacedNlos, Fate::Gated]);
    assert!(serde_json::from_value::<Status>(json!("Ok")).is_err());
}

#[test]
fn unknown_fields_are_ignored_and_bad_ids_refused() {
    let mut v: Value = serde_json::from_str(REPLAY_LINES[0]).unwrap();
    v["future_field"] = json!(1);
    let m: Estimate = serde_json::from_value(v.clone()).unwrap();
    assert_eq!(m.t, 1767225600.0);
    v["tag"] = json!("bad id");
    assert!(serde_json::from_value::<Estimate>(v).is_err());
}

#[test]
fn position_response_is_an_estimate_or_a_stored_summary() {
    let live: PositionResponse = roundtrip(REPLAY_LINES[0]);
    assert!(matches!(live, PositionResponse::Estimate(_)));
    let stored: PositionResponse =
        roundtrip(r#"{"id":"R1","t":1767225899.5,"x":2.1,"y":6.9,"z":0.0,"status":"lost"}"#);
    let PositionResponse::Stored(s) = stored else {
        panic!("a summary")
    };
    assert_eq!(s.status, Status::Lost);
}

#[test]
fn track_pages_round_trip_and_leave_out_the_last_cursor() {
    let row = r#"{"t":1767225600.5,"x":2.3,"y":2.2,"z":0.0,"cov":[0.18,-0.03,0.0,0.18,0.0,0.0],"status":"ok","scale_factor":0.79,"ranges":[{"anchor":"A1","measured_m":5.3,"used_m":4.2,"fate":"used"}]}"#;
    let page: TrackPage = roundtrip(&format!(
        r#"{{"tag":"R1","rows":[{row},{row}],"next":1767225600.5}}"#
    ));
    assert_eq!(page.rows.len(), 2);
    assert_eq!(page.next, Some(1767225600.5));
    let last = TrackPage { next: None, ..page };
    let v = serde_json::to_value(&last).unwrap();
    assert!(v.get("next").is_none(), "{v}");
    // A row is an estimate without its tag.
    let mut est: Value = serde_json::from_str(REPLAY_LINES[1]).unwrap();
    est.as_object_mut().unwrap().remove("tag");
    let r: TrackRow = roundtrip(&est.to_string());
    assert!(r.snapshot);
}

/// The one conversion between an estimate and its stored form loses nothing but the tag.
#[test]
fn estimates_convert_to_track_rows_and_back() {
    for line in REPLAY_LINES {
        let e: Estimate = serde_json::from_str(line).unwrap();
        let row = TrackRow::from(e.clone());
        let mut want: Value = serde_json::from_str(line).unwrap();
        want.as_object_mut().unwrap().remove("tag");
        assert_eq!(serde_json::to_value(&row).unwrap(), want);
        assert_eq!(row.into_estimate(e.tag.clone()), e);
    }
}

#[test]
fn the_track_csv_header_names_the_columns() {
    let cols: Vec<&str> = TRACK_CSV_HEADER.split(',').collect();
    assert_eq!(cols[..5], ["t", "x", "y", "z", "status"]);
    assert_eq!(cols.len(), 12);
    assert!(!TRACK_CSV_HEADER.ends_with('\n'));
}

#[test]
fn track_query_names_and_formats() {
    let q = TrackQuery {
        from: Some(1.5.into()),
        limit: Some(100),
        format: Some(TrackFormat::Csv.as_str().into()),
        ..TrackQuery::default()
    };
    assert_eq!(
        serde_json::to_value(&q).unwrap(),
        json!({"from": "1.5", "limit": 100, "format": "csv"})
    );
    // As a query string, and back: a time is its text.
    let text = serde_urlencoded::to_string(&q).unwrap();
    assert_eq!(text, "from=1.5&limit=100&format=csv");
    let back: TrackQuery = serde_urlencoded::from_str("from=-15m&to=2026-12-15T20:00:00Z").unwrap();
    assert_eq!(back.from, Some(crate::time::When::Ago(900.0)));
    assert_eq!(back.to, Some(crate::time::When::At(1_797_364_800.0)));
    let e = serde_urlencoded::from_str::<TrackQuery>("from=soon").unwrap_err();
    assert!(e.to_string().contains("is not a time"), "{e}");
    for f in [TrackFormat::Json, TrackFormat::Csv, TrackFormat::Geojson] {
        assert_eq!(serde_json::to_value(f).unwrap(), json!(f.as_str()));
    }
}

#[test]
fn anchor_bodies_are_facility_anchors() {
    let a: Anchor = roundtrip(r#"{"id":"A1","position":[0.0,0.0,0.0],"ranging":"css"}"#);
    assert_eq!(a.ranging, Ranging::Css);
    let full: Anchor = roundtrip(
        r#"{"id":"U1","position":[0.5,0.5,2.8],"ranging":"ultrasonic","range_variance":0.0004,"range_error_m":0.0137,"temperature_c":22.5,"frequency_hz":40000.0,"twr_formula":"symmetric","scale_correction":false}"#,
    );
    assert_eq!(full.twr_formula, Some(TwrFormula::Symmetric));
    assert!(
        serde_json::from_str::<Anchor>(r#"{"id":"A1","position":[0,0],"ranging":"css"}"#).is_err(),
        "two coordinates"
    );
    assert!(
        serde_json::from_str::<Anchor>(r#"{"id":"A1","position":[0,0,0],"ranging":"ir"}"#).is_err()
    );
    // The facility file's keys: a typo is an error, not a silently ignored setting (the
    // anchors API's `PUT` refuses it with 400).
    let err = serde_json::from_str::<Anchor>(
        r#"{"id":"A1","position":[0,0,0],"ranging":"css","colour":"red"}"#,
    )
    .unwrap_err();
    assert!(err.to_string().contains("colour"), "{err}");
}

/// Every key and every enum value of an anchor survives a round trip through its JSON.
#[test]
fn anchors_round_trip_with_every_key_and_value() {
    let base = Anchor {
        id: AnchorId::new("A1").unwrap(),
        position: [0.0, 9.0, 2.75],
        ranging: Ranging::Css,
        range_variance: None,
        range_error_m: None,
        temperature_c: None,
        frequency_hz: None,
        twr_formula: None,
        scale_correction: None,
    };
    let full = |ranging, twr| Anchor {
        ranging,
        range_variance: Some(0.0004),
        range_error_m: Some(0.0137),
        temperature_c: Some(22.5),
        frequency_hz: Some(40_000.0),
        twr_formula: Some(twr),
        scale_correction: Some(false),
        ..base.clone()
    };
    for a in [
        base.clone(),
        full(Ranging::Ultrasonic, TwrFormula::Asymmetric),
        full(Ranging::Uwb, TwrFormula::Symmetric),
        full(Ranging::Css, TwrFormula::Symmetric),
    ] {
        let text = serde_json::to_string(&a).unwrap();
        let back: Anchor = roundtrip(&text);
        assert_eq!(back, a);
    }
}

#[test]
fn geometry_bodies_round_trip() {
    let p: GeometryPoint = roundtrip(
        r#"{"singular_values":[1.3,1.1],"max_position_error_m":0.8,"sensitivity_min":0.7,"sensitivity_max":0.9,"gdop":1.2,"crlb_rms_m":0.6,"crlb_covariance_m2":[[0.2,0.0],[0.0,0.2]],"at":[4.5,4.5,0.0],"dims":2,"anchors":4,"range_error_m":2.77}"#,
    );
    assert_eq!(p.dims, 2);
    let at_origin: GeometryPoint = roundtrip(
        r#"{"singular_values":[1.0,0.5],"max_position_error_m":5.0,"sensitivity_min":null,"sensitivity_max":null,"gdop":2.0,"crlb_rms_m":1.0,"crlb_covariance_m2":[[1.0,0.0],[0.0,1.0]],"at":[0.0,0.0,0.0],"dims":2,"anchors":4,"range_error_m":2.77}"#,
    );
    assert_eq!(at_origin.sensitivity_min, None);
    let g: GeometryGrid = roundtrip(
        r#"{"xmin":-1.0,"ymin":-1.0,"step":5.5,"nx":3,"ny":1,"z":0.0,"range_error_m":2.77,"max_position_error_m":[4.1,null,3.9],"gdop":[1.6,null,1.5]}"#,
    );
    assert_eq!(g.max_position_error_m[1], None);
}

#[test]
fn system_bodies_round_trip() {
    let gw: GatewayStatus = roundtrip(
        r#"{"id":"G1","last_seen_t":null,"datagrams":0,"frames":0,"duplicates":0,"refused":0,"acked":0,"frames_refused":2}"#,
    );
    assert_eq!(gw.last_seen_t, None);
    assert_eq!(gw.frames_refused, 2);
    // A server from before `frames_refused` answers without it: read as 0.
    let older: GatewayStatus = serde_json::from_str(
        r#"{"id":"G1","last_seen_t":null,"datagrams":0,"frames":0,"duplicates":0,"refused":0,"acked":0}"#,
    )
    .unwrap();
    assert_eq!(older.frames_refused, 0);
    let h: HealthBody = roundtrip(
        r#"{"status":"degraded","store":{"healthy":true,"consecutive_failures":0,"failures":0,"dropped_rows":0,"last_error":null,"last_error_t":null},"tags":1,"queue_depth":0,"store_queue":7,"journal_error":"No space left on device"}"#,
    );
    assert_eq!(h.status, HealthStatus::Degraded);
    assert_eq!(h.store_queue, 7);
    assert_eq!(h.journal_error.as_deref(), Some("No space left on device"));
    // A body of a server from before the journal still reads.
    let old: HealthBody = serde_json::from_str(
        r#"{"status":"ok","store":{"healthy":true,"consecutive_failures":0,"failures":0,"dropped_rows":0,"last_error":null,"last_error_t":null},"tags":1,"queue_depth":0}"#,
    )
    .unwrap();
    assert_eq!(
        (old.status, old.store_queue, old.journal_error),
        (HealthStatus::Ok, 0, None)
    );
    let e: ErrorBody = roundtrip(r#"{"error":"unknown tag \"NOPE\""}"#);
    assert_eq!(e, ErrorBody::new("unknown tag \"NOPE\""));
}

proptest::proptest! {
    /// Arbitrary bytes and near-valid query strings into every API input parser: no panic,
    /// stable round trips (the stable-toolchain side of the fuzz target `api`).
    #[test]
    fn api_inputs_never_panic_and_round_trip(
        bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..200),
        q in "(from|to|limit|after|format|tags|at|step_m|bounds|optional|x)=[-0-9a-zA-Z.,:%+eEnN]{0,12}(&(from|to|limit|after|format|tags|at|step_m|bounds|optional)=[-0-9a-zA-Z.,:%+eEnN]{0,12}){0,4}",
    ) {
        crate::testing::check_api_input(&bytes);
        crate::testing::check_api_input(q.as_bytes());
    }
}

#[test]
fn events_are_flat_and_leave_out_what_their_kind_does_not_use() {
    let enter: Event = roundtrip(
        r#"{"t":1767225600.5,"kind":"enter","tag":"R1","zone":"dock","x":1.5,"y":2.0,"z":0.0}"#,
    );
    assert_eq!(enter.kind, EventKind::Enter);
    assert_eq!(enter.zone.as_ref().map(crate::ZoneId::as_str), Some("dock"));
    let exit: Event = roundtrip(
        r#"{"t":1767225610.5,"kind":"exit","tag":"R1","zone":"dock","x":1.5,"y":2.0,"z":0.0,"duration_s":10.0}"#,
    );
    assert_eq!(exit.duration_s, Some(10.0));
    let down: Event = roundtrip(r#"{"t":1.0,"kind":"anchor_down","anchor":"A1"}"#);
    assert_eq!(down.kind, EventKind::AnchorDown);
    // The stream adds its tag beside the fields: the flat shape allows it, and a client that
    // reads the message as an event ignores it.
    let mut v = serde_json::to_value(&exit).unwrap();
    v["type"] = json!("event");
    let back: Event = serde_json::from_value(v).unwrap();
    assert_eq!(back, exit);
    for k in EventKind::ALL {
        assert_eq!(serde_json::to_value(k).unwrap(), json!(k.as_str()));
        assert_eq!(k.as_str().parse::<EventKind>(), Ok(k));
    }
    assert!("entered".parse::<EventKind>().is_err());
}

#[test]
fn tag_summaries_without_registry_fields_keep_their_old_form() {
    let old = r#"{"id":"R1","t":1767225899.5,"x":2.1,"y":6.9,"z":0.0,"status":"ok"}"#;
    let s: TagSummary = roundtrip(old);
    assert_eq!(
        (s.name, s.kind, s.group, s.colour),
        (None, None, None, None)
    );
    let named: TagSummary = roundtrip(
        r##"{"id":"R1","t":1767225899.5,"x":2.1,"y":6.9,"z":0.0,"status":"ok","name":"Forklift 3","kind":"robot","group":"hall-a","colour":"#ff8800"}"##,
    );
    assert_eq!(named.name.as_deref(), Some("Forklift 3"));
    // The fields keep their order: the old ones first, as old clients read them.
    let text = serde_json::to_string(&named).unwrap();
    assert!(
        text.starts_with(
            r#"{"id":"R1","t":1767225899.5,"x":2.1,"y":6.9,"z":0.0,"status":"ok","name""#
        ),
        "{text}"
    );
}

#[test]
fn registry_bodies_round_trip_and_requests_refuse_unknown_keys() {
    let info: TagInfo = roundtrip(
        r##"{"name":"Forklift 3","kind":"robot","group":"hall-a","colour":"#FF8800","metadata":{"serial":"FL-0003","axles":2,"nested":{"a":[1,null]}}}"##,
    );
    assert_eq!(info.kind.as_deref(), Some("robot"));
    assert_eq!(info.metadata["axles"], json!(2));
    assert!(info.validate().is_ok());
    // Everything is optional; `metadata` is always written.
    let empty: TagInfo = serde_json::from_str("{}").unwrap();
    assert!(empty.is_empty());
    assert_eq!(
        serde_json::to_value(&empty).unwrap(),
        json!({"metadata": {}})
    );
    let nulls: TagInfo = serde_json::from_str(r#"{"name":null,"colour":null}"#).unwrap();
    assert!(nulls.is_empty());
    // A typo is an error naming it, and metadata is an object only.
    let err = serde_json::from_str::<TagInfo>(r##"{"color":"#ff0000"}"##).unwrap_err();
    assert!(err.to_string().contains("color"), "{err}");
    assert!(serde_json::from_str::<TagInfo>(r#"{"metadata":[1]}"#).is_err());
    assert!(serde_json::from_str::<TagInfo>(r#"{"metadata":"x"}"#).is_err());
    assert!(serde_json::from_str::<TagInfo>(r#"{"name":3}"#).is_err());

    let entry: RegistryEntry = roundtrip(
        r##"{"id":"F3","name":"Forklift 3","colour":"#ff8800","metadata":{"serial":"FL-0003"},"updated_t":1797155190.5}"##,
    );
    assert_eq!(entry.info().name.as_deref(), Some("Forklift 3"));
    assert_eq!(
        RegistryEntry::new(entry.id.clone(), entry.info(), entry.updated_t),
        entry
    );
    // An answer with a field of a later server still reads.
    let later: RegistryEntry =
        serde_json::from_str(r#"{"id":"F3","metadata":{},"updated_t":1.0,"profile":"robots"}"#)
            .unwrap();
    assert_eq!(later.id.as_str(), "F3");

    let row: RegistryRow = roundtrip(r#"{"id":"F3","kind":"cart","metadata":{}}"#);
    let (id, info) = row.clone().into_parts();
    assert_eq!(RegistryRow::new(id, info), row);
    assert!(serde_json::from_str::<RegistryRow>(r#"{"id":"bad id"}"#).is_err());
    assert!(serde_json::from_str::<RegistryRow>(r#"{"id":"F3","updated_t":1}"#).is_err());
    let s: ImportSummary = roundtrip(r#"{"created":3,"replaced":1}"#);
    assert_eq!(s.created, 3);
}

#[test]
fn tag_info_validation_names_the_field_and_the_rule() {
    let with = |f: &dyn Fn(&mut TagInfo)| {
        let mut i = TagInfo::default();
        f(&mut i);
        i.validate().map_err(|e| e.to_string())
    };
    assert_eq!(with(&|_| {}), Ok(()));
    assert_eq!(with(&|i| i.name = Some("é".repeat(128))), Ok(()));
    assert_eq!(
        with(&|i| i.name = Some("é".repeat(129))),
        Err("name: 129 characters, at most 128".into())
    );
    assert_eq!(
        with(&|i| i.name = Some(String::new())),
        Err("name: empty (leave it out instead)".into())
    );
    assert_eq!(
        with(&|i| i.name = Some("a\nb".into())),
        Err("name: contains the control character '\\n'".into())
    );
    assert!(
        with(&|i| i.name = Some("x\u{85}".into())).is_err(),
        "C1 control"
    );
    assert_eq!(with(&|i| i.kind = Some("robot".into())), Ok(()));
    assert_eq!(with(&|i| i.group = Some("Hall_A.2:east-1".into())), Ok(()));
    assert_eq!(
        with(&|i| i.kind = Some("fork lift".into())),
        Err("kind: \"fork lift\" contains ' ', allowed are A-Z a-z 0-9 . _ : -".into())
    );
    assert_eq!(
        with(&|i| i.group = Some("g".repeat(65))),
        Err("group: 65 characters, at most 64".into())
    );
    assert!(with(&|i| i.kind = Some(String::new())).is_err());
    for ok in ["#ff8800", "#FF8800", "#000000", "#aBcDeF"] {
        assert_eq!(with(&|i| i.colour = Some(ok.into())), Ok(()), "{ok}");
    }
    for bad in [
        "red", "#ff880", "#ff88000", "ff8800", "#gg0000", "#ff 800", "", "#ff880é",
    ] {
        assert_eq!(
            with(&|i| i.colour = Some(bad.into())),
            Err(format!(
                "colour: {bad:?} is not #rrggbb (a # and six hex digits)"
            )),
            "{bad}"
        );
    }
    // The metadata's limit counts its compact JSON: `{"k":"xxx..."}` is 8 bytes plus the text.
    let sized = |n: usize| {
        let mut i = TagInfo::default();
        i.metadata.insert("k".into(), json!("x".repeat(n)));
        i
    };
    assert_eq!(
        sized(MAX_TAG_METADATA_BYTES - 8).metadata_json().len(),
        MAX_TAG_METADATA_BYTES
    );
    assert!(sized(MAX_TAG_METADATA_BYTES - 8).validate().is_ok());
    assert_eq!(
        sized(MAX_TAG_METADATA_BYTES - 7)
            .validate()
            .unwrap_err()
            .to_string(),
        "metadata: 16385 bytes as JSON, at most 16384"
    );
}
