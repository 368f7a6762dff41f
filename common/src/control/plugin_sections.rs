//! The sections of a build's own controllers in the controllers file: `[plugins.<id>]`, one
//! per controller registered by that build ([`crate::control::registry::register_plugins`])
//! whose entry takes one (`Entry::check_section`). The shipped controllers' parameters are
//! typed fields of [`super::controllers_file::ControllersConfig`]; a build's own are tables here, read by the
//! controller's `build` (`LawContext::section`) and checked at load by its entry, so that
//! adding a controller with parameters is its module, its registry line and its section.
//!
//! In a TOML or JSON file the sections are tables. In a recording's postcard (which cannot
//! hold a schemaless table) each is its TOML text, parsed back on reading.

use std::collections::BTreeMap;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// `[plugins.<id>]` tables, by controller id.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PluginSections(BTreeMap<String, toml::Table>);

impl PluginSections {
    /// The section of a controller, if the file has one.
    pub fn get(&self, id: &str) -> Option<&toml::Table> {
        self.0.get(id)
    }

    /// Sets a controller's section (tests and tools that build a config in code).
    pub fn insert(&mut self, id: &str, section: toml::Table) {
        self.0.insert(id.to_string(), section);
    }

    /// The ids that have a section, in order.
    pub fn ids(&self) -> impl Iterator<Item = &str> {
        self.0.keys().map(String::as_str)
    }
}

impl Serialize for PluginSections {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        if s.is_human_readable() {
            return self.0.serialize(s);
        }
        let text: BTreeMap<&str, String> = self
            .0
            .iter()
            .map(|(id, t)| (id.as_str(), t.to_string()))
            .collect();
        text.serialize(s)
    }
}

impl<'de> Deserialize<'de> for PluginSections {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<PluginSections, D::Error> {
        if d.is_human_readable() {
            return BTreeMap::deserialize(d).map(PluginSections);
        }
        let text = BTreeMap::<String, String>::deserialize(d)?;
        let mut sections = BTreeMap::new();
        for (id, t) in text {
            let table = t
                .parse::<toml::Table>()
                .map_err(|e| serde::de::Error::custom(format!("plugins.{id}: {e}")))?;
            sections.insert(id, table);
        }
        Ok(PluginSections(sections))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sections_round_trip_through_toml_json_and_postcard() {
        #[derive(Debug, PartialEq, Serialize, Deserialize)]
        struct File {
            #[serde(default)]
            plugins: PluginSections,
        }
        let file: File = toml::from_str(
            "[plugins.mine]\ngain = 0.5\nbins = 3\n[plugins.mine.inner]\nxs = [1.0, 2.0]\n",
        )
        .unwrap();
        let mine = file.plugins.get("mine").expect("the section");
        assert_eq!(mine["gain"].as_float(), Some(0.5));
        assert_eq!(mine["bins"].as_integer(), Some(3));
        let bytes = postcard::to_allocvec(&file).unwrap();
        assert_eq!(postcard::from_bytes::<File>(&bytes).unwrap(), file);
        let json = serde_json::to_string(&file).unwrap();
        assert_eq!(serde_json::from_str::<File>(&json).unwrap(), file);
        let none: File = toml::from_str("").unwrap();
        assert_eq!(none.plugins.ids().count(), 0);
    }
}
