//! The tag registry (`tag_info`): round trips, 201/200 bookkeeping, atomic imports, the
//! table's CHECKs, a restart, and a locked database.

use std::time::Duration;

use belfry_proto::TagId;
use belfry_proto::api::{RegistryEntry, TagInfo};
use serde_json::json;

use super::super::{Store, StoreError};
use super::{T0, TempDir};

fn id(s: &str) -> TagId {
    TagId::new(s).unwrap()
}

fn forklift() -> TagInfo {
    let mut metadata = serde_json::Map::new();
    metadata.insert("serial".into(), json!("FL-0003"));
    metadata.insert("axles".into(), json!(2));
    metadata.insert("notes".into(), json!({"service": [2026, null, "é"]}));
    TagInfo {
        name: Some("Forklift 3 – Halle Ost".into()),
        kind: Some("robot".into()),
        group: Some("hall-a".into()),
        colour: Some("#FF8800".into()),
        metadata,
    }
}

#[tokio::test]
async fn entries_round_trip_replace_delete_and_survive_a_restart() {
    let dir = TempDir::new("registry");
    let store = Store::open(&dir.db()).await.unwrap();
    assert_eq!(store.tag_info("F3").await.unwrap(), None);
    assert!(store.registry().await.unwrap().is_empty());

    let info = forklift();
    assert!(
        store.put_tag_info(&id("F3"), &info, T0).await.unwrap(),
        "created"
    );
    let want = RegistryEntry::new(id("F3"), info.clone(), T0);
    assert_eq!(store.tag_info("F3").await.unwrap(), Some(want.clone()));
    // Every field unset: stored as NULLs and `{}`, read back as unset.
    let empty = TagInfo::default();
    assert!(
        store
            .put_tag_info(&id("A0"), &empty, T0 + 1.0)
            .await
            .unwrap()
    );
    assert_eq!(
        store.tag_info("A0").await.unwrap().unwrap().info(),
        TagInfo::default()
    );
    // A replace is a replace: fields left out are gone.
    let renamed = TagInfo {
        name: Some("Forklift 3".into()),
        ..TagInfo::default()
    };
    assert!(
        !store
            .put_tag_info(&id("F3"), &renamed, T0 + 2.0)
            .await
            .unwrap(),
        "replaced"
    );
    let got = store.tag_info("F3").await.unwrap().unwrap();
    assert_eq!(got, RegistryEntry::new(id("F3"), renamed.clone(), T0 + 2.0));
    let ids: Vec<String> = store
        .registry()
        .await
        .unwrap()
        .into_iter()
        .map(|e| e.id.to_string())
        .collect();
    assert_eq!(ids, ["A0", "F3"], "sorted by id");

    assert!(store.delete_tag_info("A0").await.unwrap());
    assert!(!store.delete_tag_info("A0").await.unwrap());
    assert_eq!(store.tag_info("A0").await.unwrap(), None);
    store.close().await;

    let store = Store::open(&dir.db()).await.unwrap();
    assert_eq!(
        store.registry().await.unwrap(),
        [RegistryEntry::new(id("F3"), renamed, T0 + 2.0)]
    );
    store.close().await;
}

#[tokio::test]
async fn an_import_is_all_or_nothing() {
    let dir = TempDir::new("registry-import");
    let store = Store::open(&dir.db()).await.unwrap();
    let before = TagInfo {
        name: Some("kept".into()),
        ..TagInfo::default()
    };
    store.put_tag_info(&id("R1"), &before, T0).await.unwrap();

    let named = |n: &str| TagInfo {
        name: Some(n.into()),
        ..TagInfo::default()
    };
    // The third row is one the API would refuse (not validated here, as if a caller forgot):
    // the table's CHECK fails it inside the transaction, after the first two were written.
    let bad = TagInfo {
        colour: Some("red".into()),
        ..TagInfo::default()
    };
    let rows = vec![
        (id("R1"), named("replaced?")),
        (id("R2"), named("new?")),
        (id("R3"), bad),
        (id("R4"), named("never reached")),
    ];
    let err = store.import_tag_info(&rows, T0 + 1.0).await.unwrap_err();
    assert!(
        matches!(&err, StoreError::Sql(sqlx::Error::Database(d)) if d.message().contains("CHECK")),
        "{err:?}"
    );
    assert_eq!(
        store.registry().await.unwrap(),
        [RegistryEntry::new(id("R1"), before.clone(), T0)],
        "nothing of the failed import is stored"
    );

    // The same import without the bad row: counted, and a later row of an id wins.
    let rows = vec![
        (id("R1"), named("replaced")),
        (id("R2"), named("first")),
        (id("R2"), named("second")),
    ];
    assert_eq!(
        store.import_tag_info(&rows, T0 + 2.0).await.unwrap(),
        (1, 2)
    );
    let names: Vec<_> = store
        .registry()
        .await
        .unwrap()
        .into_iter()
        .map(|e| (e.id.to_string(), e.name.unwrap(), e.updated_t))
        .collect();
    assert_eq!(
        names,
        [
            ("R1".to_owned(), "replaced".to_owned(), T0 + 2.0),
            ("R2".to_owned(), "second".to_owned(), T0 + 2.0)
        ]
    );
    assert_eq!(store.import_tag_info(&[], T0).await.unwrap(), (0, 0));
    store.close().await;
}

/// The CHECKs of the migration refuse each rule SQL can say, so another writer cannot store
/// what the API would refuse (and what this server could not read back).
#[tokio::test]
async fn the_table_refuses_entries_the_api_would() {
    let dir = TempDir::new("registry-check");
    let store = Store::open(&dir.db()).await.unwrap();
    let ok = "INSERT INTO tag_info (id, name, kind, group_name, colour, metadata, updated_t) \
              VALUES ('T1', 'a', 'robot', 'g:1', '#00aaFF', '{\"k\":1}', 0)";
    sqlx::query(ok).execute(&store.pool).await.unwrap();
    for (column, value) in [
        ("name", "''"),
        ("name", "printf('%.129c', 'x')"),
        ("kind", "'fork lift'"),
        ("kind", "''"),
        ("group_name", "printf('%.65c', 'g')"),
        ("colour", "'red'"),
        ("colour", "'#00aaFG'"),
        ("colour", "'#00aaFF0'"),
        ("metadata", "'[1]'"),
        ("metadata", "'{'"),
        ("metadata", "json_object('k', printf('%.16380c', 'x'))"),
    ] {
        let sql = format!("UPDATE tag_info SET {column} = {value} WHERE id = 'T1'");
        let res = sqlx::query(&sql).execute(&store.pool).await;
        assert!(res.is_err(), "{sql} was stored");
    }
    // At the limit exactly: 16384 bytes of JSON.
    sqlx::query(
        "UPDATE tag_info SET metadata = json_object('k', printf('%.16376c', 'x')) WHERE id = 'T1'",
    )
    .execute(&store.pool)
    .await
    .unwrap();
    assert_eq!(
        store
            .tag_info("T1")
            .await
            .unwrap()
            .unwrap()
            .info()
            .metadata_json()
            .len(),
        16384
    );
    // A row of metadata the server cannot read is an error naming the tag, not a panic.
    sqlx::query("INSERT INTO tag_info (id, updated_t) VALUES ('bad id', 0)")
        .execute(&store.pool)
        .await
        .unwrap();
    let err = store.registry().await.unwrap_err();
    assert!(err.to_string().contains("bad id"), "{err}");
    store.close().await;
}

/// A change while another process holds the write lock past the busy timeout fails with the
/// SQLite busy error (which the HTTP layer answers with 503), and changes nothing.
#[tokio::test]
async fn a_change_behind_a_locked_database_is_a_busy_error() {
    use sqlx::Connection;
    let dir = TempDir::new("registry-locked");
    let store = Store::open(&dir.db()).await.unwrap();
    let mut other = sqlx::SqliteConnection::connect(&format!("sqlite://{}", dir.db().display()))
        .await
        .unwrap();
    sqlx::raw_sql("BEGIN IMMEDIATE")
        .execute(&mut other)
        .await
        .unwrap();
    let put = tokio::time::timeout(
        Duration::from_secs(30),
        store.put_tag_info(&id("F3"), &forklift(), T0),
    )
    .await
    .expect("the busy timeout ends the wait");
    match put {
        Err(StoreError::Sql(sqlx::Error::Database(d))) => {
            assert!(
                matches!(d.code().as_deref(), Some("5" | "6" | "517")),
                "{d:?}"
            );
        }
        other => panic!("{other:?}"),
    }
    sqlx::raw_sql("ROLLBACK").execute(&mut other).await.unwrap();
    other.close().await.unwrap();
    assert_eq!(store.tag_info("F3").await.unwrap(), None);
    store.close().await;
}
