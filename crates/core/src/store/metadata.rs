//! What a result file says about itself: the artwork, the rig, the capture and the
//! reconstruction, written into every result EXR (header attributes) and PNG preview
//! (text chunks), so a map copied out of its session folder still says where it came
//! from.

use serde_json::Value;

use super::manifest::StackManifest;

/// The object a session images, as its manifest records it (`capture.artwork`).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Artwork {
    /// The museum's number for the object.
    pub accession_number: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub title: String,
}

/// The description every result file carries.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Metadata {
    /// The museum's number for the object, and its title, where the session was given
    /// them.
    pub accession_number: Option<String>,
    pub title: Option<String>,
    /// The rig profile's name.
    pub rig_profile: Option<String>,
    /// Light positions in the stack.
    pub light_count: usize,
    /// When the capture started (RFC 3339, UTC).
    pub captured: Option<String>,
    /// The reconstruction method, and its parameters as JSON.
    pub method: String,
    pub parameters: String,
    /// This software and its version.
    pub software: String,
}

impl Metadata {
    /// What a stack's manifest says of its capture (the session's `capture` section:
    /// `artwork`, `profile`, `started`), with the method that reconstructed it.
    pub fn of_stack(manifest: &StackManifest, method: &str, parameters: &Value) -> Metadata {
        let capture = manifest.capture.as_ref();
        let text = |value: Option<&Value>| {
            value
                .and_then(Value::as_str)
                .filter(|s| !s.is_empty())
                .map(str::to_string)
        };
        let artwork = capture.and_then(|c| c.get("artwork"));
        Metadata {
            accession_number: text(artwork.and_then(|a| a.get("accession_number"))),
            title: text(artwork.and_then(|a| a.get("title"))),
            rig_profile: text(capture.and_then(|c| c.get("profile"))),
            light_count: manifest.frames.len(),
            captured: text(capture.and_then(|c| c.get("started"))),
            method: method.to_string(),
            parameters: parameters.to_string(),
            software: concat!("reflectd ", env!("CARGO_PKG_VERSION")).to_string(),
        }
    }

    /// OpenEXR header attributes: the standard `comments`, `capDate` and `software`
    /// (`ImfStandardAttributes.h`: `capDate` is "YYYY:MM:DD hh:mm:ss", local time, here
    /// UTC with `utcOffset` 0), and reflectd's own, as text.
    pub fn exr_text(&self) -> Vec<(&'static str, String)> {
        let mut out = Vec::new();
        if let Some(title) = &self.title {
            out.push(("comments", title.clone()));
        }
        if let Some(date) = self.captured.as_deref().and_then(exr_date) {
            out.push(("capDate", date));
        }
        out.push(("software", self.software.clone()));
        out.extend(self.own());
        out
    }

    /// PNG text chunks: the registered keywords `Title`, `Creation Time` and `Software`
    /// (PNG specification, 11.3.4.2), and reflectd's own.
    pub fn png_text(&self) -> Vec<(&'static str, String)> {
        let mut out = Vec::new();
        if let Some(title) = &self.title {
            out.push(("Title", title.clone()));
        }
        if let Some(captured) = &self.captured {
            out.push(("Creation Time", captured.clone()));
        }
        out.push(("Software", self.software.clone()));
        out.extend(self.own());
        out
    }

    /// reflectd's own fields, one name for both formats.
    fn own(&self) -> Vec<(&'static str, String)> {
        let mut out = Vec::new();
        if let Some(number) = &self.accession_number {
            out.push(("accessionNumber", number.clone()));
        }
        if let Some(title) = &self.title {
            out.push(("artworkTitle", title.clone()));
        }
        if let Some(profile) = &self.rig_profile {
            out.push(("rigProfile", profile.clone()));
        }
        out.push(("lightCount", self.light_count.to_string()));
        if let Some(captured) = &self.captured {
            out.push(("captureDate", captured.clone()));
        }
        out.push(("method", self.method.clone()));
        out.push(("methodParameters", self.parameters.clone()));
        out
    }
}

/// RFC 3339 (`2026-12-17T03:52:12Z`, or with fractional seconds) as OpenEXR's `capDate`
/// (`2026:12:17 03:52:12`); None if it is not of that form.
fn exr_date(rfc3339: &str) -> Option<String> {
    let (date, time) = rfc3339.split_once('T')?;
    let time = time.get(..8)?;
    let date: Vec<&str> = date.split('-').collect();
    let well_formed = date.len() == 3
        && date.iter().all(|p| p.chars().all(|c| c.is_ascii_digit()))
        && time.as_bytes().iter().enumerate().all(|(i, b)| match i {
            2 | 5 => *b == b':',
            _ => b.is_ascii_digit(),
        });
    well_formed.then(|| format!("{}:{}:{} {time}", date[0], date[1], date[2]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capture_dates_are_written_as_openexr_wants_them() {
        assert_eq!(
            exr_date("2026-12-17T03:52:12.123Z").as_deref(),
            Some("2026:12:17 03:52:12")
        );
        assert_eq!(
            exr_date("2026-12-17T03:52:12Z").as_deref(),
            Some("2026:12:17 03:52:12")
        );
        assert_eq!(exr_date("yesterday"), None);
        assert_eq!(exr_date("2026-12-17T3:5"), None);
    }
}
