//! The OpenAPI document as the handlers keep it: what `utoipa` derives from the types
//! and annotations, completed with what the handlers check beyond the types, so that a
//! request the document allows is one the daemon takes and one it refuses breaks the
//! document (`tests/it/api_contract.rs` holds the daemon to it with schemathesis):
//!
//! - this rig's plans ([`super::plan::schemas`]: its profile's name, its lights, each
//!   method's light counts, the bracket's range);
//! - the path parameters' patterns and names, from the same constants the handlers
//!   check them with; `/relight`'s query as one object per mode, so that a mode's own
//!   parameters, and the light's x, y, z together, are in the document;
//! - the statuses every route can answer beyond its own: 400 for a malformed path or
//!   query, 401 and 403 where the daemon has tokens, 429 past the rate limit;
//! - links from a new session (`POST /sessions`, `POST /queue`) to every route that
//!   takes its id, for clients (and schemathesis's stateful tests) to follow.

use serde_json::{Map, Value, json};

use reflectd_core::profile::Profile;

use super::api::{EXPORTS, MAP_TYPES, RESULTS_TYPES};

/// A file name as the handlers check it: a stem of `stem` characters (a regex class),
/// a dot, and one of the extensions of `types`.
fn file_pattern(stem: &str, types: &[(&str, &str)]) -> String {
    let kinds: Vec<&str> = types.iter().map(|(kind, _)| *kind).collect();
    format!("^[{stem}]+\\.({})$", kinds.join("|"))
}

/// The 200 of a file route: each type it sends.
fn file_types(description: &str, types: impl IntoIterator<Item = &'static str>) -> Value {
    let mut content = Map::new();
    for kind in types {
        let schema = match kind {
            // A JSON file (a manifest, a dome, a report), whatever its shape.
            "application/json" => json!({ "description": "A JSON document" }),
            _ => json!({ "$ref": "#/components/schemas/Binary" }),
        };
        content.insert(kind.into(), json!({ "schema": schema }));
    }
    json!({ "description": description, "content": content })
}

fn problem(description: &str) -> Value {
    json!({
        "description": description,
        "content": {
            "application/problem+json": {
                "schema": { "$ref": "#/components/schemas/ProblemBody" }
            }
        }
    })
}

/// The document `doc` (utoipa's) completed for a daemon on `rig`.
pub(super) fn document(mut doc: Value, rig: &Profile) -> Value {
    // This rig's plans, in place of the types' own schemas.
    let schemas = doc["components"]["schemas"]
        .as_object_mut()
        .expect("the document has schemas");
    for (name, schema) in super::plan::schemas(rig) {
        schemas.insert(name.into(), schema);
    }
    schemas.remove("LightPlan");

    let paths = doc["paths"]
        .as_object_mut()
        .expect("the document has paths");
    for (path, item) in paths.iter_mut() {
        for (method, op) in item.as_object_mut().expect("a path item").iter_mut() {
            every_status(path, method, op);
        }
    }

    // Path parameters the handlers check beyond "a string", as `map_file`,
    // `results_file` and `export_file` check them (a stem of lowercase letters and `_`;
    // of those, digits and `-`; a known export), and the types each sends.
    let map = "/api/v1/sessions/{id}/maps/{file}";
    set_param(
        &mut doc,
        map,
        "file",
        json!({ "type": "string", "pattern": file_pattern("a-z_", &MAP_TYPES), "example": "normal.png" }),
    );
    doc["paths"][map]["get"]["responses"]["200"] = file_types(
        "The map (image/x-exr) or its preview (image/png)",
        MAP_TYPES.map(|(_, t)| t),
    );
    for (path, example) in [
        ("/api/v1/sessions/{id}/sampling/{file}", "sigma1.png"),
        ("/api/v1/sessions/{id}/sampling/sphere/{file}", "sheet.png"),
    ] {
        set_param(
            &mut doc,
            path,
            "file",
            json!({ "type": "string", "pattern": file_pattern("a-z0-9_-", &RESULTS_TYPES), "example": example }),
        );
        doc["paths"][path]["get"]["responses"]["200"] = file_types(
            "The file, typed by its extension",
            RESULTS_TYPES.map(|(_, t)| t),
        );
    }
    let exports = "/api/v1/sessions/{id}/exports/{file}";
    let names: Vec<&str> = EXPORTS.iter().map(|(name, _)| *name).collect();
    set_param(
        &mut doc,
        exports,
        "file",
        json!({ "type": "string", "enum": names }),
    );
    let mut types: Vec<&'static str> = EXPORTS.iter().map(|(_, t)| *t).collect();
    types.sort();
    types.dedup();
    doc["paths"][exports]["get"]["responses"]["200"] =
        file_types("The file, as an attachment", types);
    set_param(
        &mut doc,
        "/api/v1/sessions/{id}/frames/{index}",
        "index",
        json!({ "type": "integer", "minimum": 0, "maximum": u32::MAX }),
    );
    // Deleting needs `confirm=true`: false or absent is a 400.
    if let Some(confirm) = param(&mut doc, "/api/v1/sessions/{id}", "delete", "confirm") {
        confirm["required"] = json!(true);
        confirm["schema"] = json!({ "type": "boolean", "enum": [true] });
    }
    relight_query(&mut doc, rig);
    links(&mut doc);
    doc
}

/// The statuses every route can answer beyond its own.
fn every_status(path: &str, method: &str, op: &mut Value) {
    let takes_params = path.contains('{')
        || op["parameters"]
            .as_array()
            .is_some_and(|p| p.iter().any(|p| p["in"] == "query"));
    let responses = op["responses"]
        .as_object_mut()
        .expect("an operation has responses");
    let mut add = |status: &str, response: Value| {
        responses.entry(status).or_insert(response);
    };
    if takes_params {
        add(
            "400",
            problem("A malformed path or query parameter (the detail says which)"),
        );
    }
    add(
        "401",
        problem("No token, or an unknown one (only where the daemon's configuration has tokens)"),
    );
    if method != "get" {
        add(
            "403",
            problem("A viewer's token: changing anything needs an operator's"),
        );
    }
    let mut too_many = problem("Past the rate limit of requests per client (`requests_per_10s`)");
    too_many["headers"] = json!({
        "Retry-After": {
            "description": "Seconds until the client's next window",
            "schema": { "type": "integer", "minimum": 1 }
        }
    });
    add("429", too_many);
}

/// The parameter `name` of the operation `method` on `path`.
fn param<'a>(doc: &'a mut Value, path: &str, method: &str, name: &str) -> Option<&'a mut Value> {
    doc["paths"][path][method]["parameters"]
        .as_array_mut()?
        .iter_mut()
        .find(|p| p["name"] == name)
}

fn set_param(doc: &mut Value, path: &str, name: &str, schema: Value) {
    let p = param(doc, path, "get", name).unwrap_or_else(|| panic!("{path} takes {name}"));
    p["schema"] = schema;
}

/// `/relight`'s query as one object per mode (`style: form, explode: true`: its
/// properties are the query's parameters), each with the light and exposure the mode
/// takes and its own parameters' ranges ([`reflectd_reconstruct::enhance::MODES`], what
/// `Mode::from_params` checks against), `additionalProperties: false`: another mode's
/// parameter is a 400, as are x, y, z apart.
///
/// The light's z is in front of the surface: on a rig whose surface is the plane z = 0
/// facing +z (every profile in `rig-profiles/`), both a point light's and a direction's
/// z must be above 0, and the document says so; on another plane the 400 says it.
fn relight_query(doc: &mut Value, rig: &Profile) {
    use reflectd_reconstruct::enhance::MODES;
    let path = "/api/v1/sessions/{id}/relight";
    let flat = rig.surface.point.z == 0.0
        && rig.surface.normal.x == 0.0
        && rig.surface.normal.y == 0.0
        && rig.surface.normal.z > 0.0;
    let mut z = json!({ "type": "number", "description": "metres (world frame)" });
    if flat {
        z["exclusiveMinimum"] = json!(0.0);
        z["description"] = json!("metres (world frame), in front of the surface (z > 0)");
    }
    let (wlo, whi) = super::api::WHITE_RANGE;
    let exposure = json!({
        "intensity": {
            "type": "number", "exclusiveMinimum": 0.0,
            "description": "Radiant intensity, W/sr; default: the stack's lights' mean",
        },
        "white": {
            "type": "number", "minimum": wlo, "maximum": whi,
            "description": "The radiance shown as white; default: the render's 99.5th percentile",
        },
    });
    let mut variants = Vec::new();
    for (mode, params) in MODES {
        let mut properties = Map::new();
        let mut required = vec![];
        properties.insert("mode".into(), json!({ "type": "string", "enum": [mode] }));
        if mode != "plain" {
            required.push("mode");
        }
        let raking = mode == "raking";
        if raking {
            // Its own light, a point at the stack's lights' distance.
            properties.insert(
                "directional".into(),
                json!({ "type": "boolean", "enum": [false] }),
            );
        } else {
            for axis in ["x", "y"] {
                properties.insert(
                    axis.into(),
                    json!({ "type": "number", "description": "metres (world frame)" }),
                );
            }
            properties.insert("z".into(), z.clone());
            properties.insert(
                "directional".into(),
                json!({ "type": "boolean", "description": "x, y, z are a direction toward the light, not its position" }),
            );
            required.extend(["x", "y", "z"]);
        }
        for (name, schema) in exposure.as_object().expect("an object") {
            properties.insert(name.clone(), schema.clone());
        }
        for p in params.iter() {
            properties.insert(
                p.name.into(),
                json!({
                    "type": "number",
                    "minimum": p.min,
                    "maximum": p.max,
                    "default": p.default,
                    "description": p.what,
                }),
            );
        }
        variants.push(json!({
            "type": "object",
            "title": mode,
            "properties": properties,
            "required": required,
            "additionalProperties": false,
        }));
    }
    let query = json!({
        "name": "light",
        "in": "query",
        "style": "form",
        "explode": true,
        "required": true,
        "description": "The light and the mode, as the query's parameters: `mode` (default plain) and its own parameters; x, y, z (metres, world frame; with directional=true a direction toward the light) for every mode but raking, which places its own light at `elevation` and `azimuth`; intensity and white for any.",
        "schema": { "type": "object", "oneOf": variants },
    });
    let parameters = doc["paths"][path]["get"]["parameters"]
        .as_array_mut()
        .expect("/relight has parameters");
    parameters.retain(|p| p["in"] != "query");
    parameters.push(query);
}

/// Links from a new session to every route that takes its id.
fn links(doc: &mut Value) {
    let mut targets = Map::new();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        if !path.contains("{id}") {
            continue;
        }
        for (method, op) in item.as_object().expect("a path item") {
            let id = op["operationId"]
                .as_str()
                .expect("every operation has an id");
            targets.insert(
                id.to_string(),
                json!({
                    "operationId": id,
                    "parameters": { "id": "$response.body#/id" },
                    "description": format!("{} {path} of the new session", method.to_uppercase()),
                }),
            );
        }
    }
    for path in ["/api/v1/sessions", "/api/v1/queue"] {
        doc["paths"][path]["post"]["responses"]["201"]["links"] = Value::Object(targets.clone());
    }
}
