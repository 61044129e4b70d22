//! Which version of every kernel family runs on an adapter, decided in one
//! place: [`KernelChoice`].
//!
//! Each family keeps its rule (what won where we measured, from the
//! adapter's features and limits: software or hardware, 8-lane subgroups,
//! workgroup limits). One variable overrides the rules, for kernel engineers:
//!
//! ```text
//! D2VLA_KERNELS="gemm=sg8,attention=sg-lane,row_lanes=256"
//! ```
//!
//! a comma-separated list of `family=version` (spaces ignored, a later entry
//! for a family wins; each `gemm=` entry also sets its lane block, so
//! `gemm=rb16,gemm=sg8` runs `sg8`, and `rb16` wherever `rb` is forced). [`FAMILIES`] lists every family and its versions; an
//! unknown family or version is an [`Error::Invalid`] naming it and listing
//! the known ones. Tests and benches force versions through the same
//! grammar, in-process: [`crate::Kernels::with_choice`]`("gemm=rb16")`.
//! [`KernelChoice::report`] says, per family, the version chosen and why
//! (`d2vla info` prints it).

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::{attention, gemm, mha, norm, resize, select};

/// The variable that overrides the rules.
pub const ENV: &str = "D2VLA_KERNELS";

/// Every family `D2VLA_KERNELS` knows, with the versions it takes.
pub const FAMILIES: &[(&str, &str)] = &[
    ("gemm", "sg, sg8, sg4, rb, rb16, rb8, tiled"),
    ("gemm_backward", "sg, portable"),
    ("norm_fusion", "gemm, apart"),
    (
        "attention",
        "sg, sg-split, sg-free, sg-lane, lane, portable",
    ),
    ("attention_stats", "stored, recompute"),
    ("norm", "rows, lanes"),
    ("row_lanes", "a power of two up to 1024"),
    ("select_lanes", "a power of two in 32..=256"),
    ("mha", "lane, tiled"),
    ("mha_rows", "16, 32"),
    ("mha_keys", "16, 32, 48, 64"),
    ("mha_lanes", "a multiple of 8 up to 1024"),
    ("resize", "fused, separable"),
];

/// The families with no choice to make for an adapter (`d2vla info` lists
/// them after the ones above): the version, and what decides per call.
pub const SINGLE: &[(&str, &str, &str)] = &[
    (
        "softmax",
        "rows",
        "one version; a vec4 module where rows and offsets allow, per call",
    ),
    (
        "elementwise",
        "rows",
        "one version; a vec4 module where sizes and offsets allow, per call",
    ),
    (
        "attention_backward",
        "sg-lane / lane / row",
        "dQ 8 rows a lane up to head dim 32 (keys by broadcast with 8-lane subgroups), a row a lane above",
    ),
    ("embed", "gather", "one version"),
    ("time", "sinusoid", "one version"),
    (
        "patch",
        "im2col",
        "one version (im2col, then the GEMM above)",
    ),
    (
        "select",
        "top-k",
        "one version (its lanes: select_lanes above)",
    ),
    ("score", "ema", "one version"),
    (
        "kv_residual",
        "gemm",
        "the GEMM's epilogue (the GEMM's version above)",
    ),
];

/// Versions forced over the rules: `family=version` pairs, in order.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Overrides {
    entries: Vec<(&'static str, String)>,
}

impl Overrides {
    /// Parses `family=version,…` (the grammar of `D2VLA_KERNELS`). Families
    /// are checked here; versions when the choice is made for an adapter.
    pub fn parse(spec: &str) -> Result<Self> {
        let mut entries = Vec::new();
        for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let Some((family, version)) = item.split_once('=') else {
                return Err(Error::Invalid {
                    op: ENV,
                    detail: format!("'{item}' is not family=version"),
                });
            };
            let (family, version) = (family.trim(), version.trim());
            let Some(&(known, _)) = FAMILIES.iter().find(|f| f.0 == family) else {
                let names: Vec<_> = FAMILIES.iter().map(|f| f.0).collect();
                return Err(Error::Invalid {
                    op: ENV,
                    detail: format!(
                        "unknown kernel family '{family}' (known: {})",
                        names.join(", ")
                    ),
                });
            };
            entries.push((known, version.to_string()));
        }
        Ok(Overrides { entries })
    }

    /// `D2VLA_KERNELS`, or none when it is unset.
    pub fn from_env() -> Result<Self> {
        match std::env::var(ENV) {
            Ok(spec) => Self::parse(&spec),
            Err(_) => Ok(Self::default()),
        }
    }

    /// The version forced for `family` (the last entry naming it).
    pub fn get(&self, family: &str) -> Option<&str> {
        self.entries
            .iter()
            .rev()
            .find(|e| e.0 == family)
            .map(|e| e.1.as_str())
    }

    /// Every version forced for `family`, in order.
    pub fn all<'a>(&'a self, family: &'a str) -> impl Iterator<Item = &'a str> + 'a {
        self.entries
            .iter()
            .filter(move |e| e.0 == family)
            .map(|e| e.1.as_str())
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// Every family's version for one adapter, made once in
/// [`crate::Kernels::new`]; every dispatch reads it from there.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct KernelChoice {
    pub gemm: gemm::GemmVariant,
    /// W rows a lane of the subgroup GEMM for every weight: 8 (`gemm_sg8`)
    /// or 4 (`gemm_sg4`); `None`: 8 for weight parts of 512 rows or more, 4
    /// below.
    pub gemm_cols: Option<u32>,
    /// Rows and columns a lane of the register-blocked GEMM for every
    /// weight: 16 (`gemm_rb16`) or 8 (`gemm_rb`); `None`: 16 for f32
    /// weight parts of 512 rows or more, else 8.
    pub gemm_block: Option<u32>,
    /// The GEMM input gradient (real-time chunking's backward) by subgroup
    /// broadcast (`sg`, 8-lane subgroups) instead of the portable version.
    pub gemm_backward_sg: bool,
    pub attention: attention::AttentionVariant,
    /// The attention stores its scores for the statistics pass where its
    /// version and size can ([`attention::score_layout`]) instead of the
    /// statistics computing them again (stored by default).
    pub stored_scores: bool,
    /// Lanes per row of the row kernels (norms, softmax).
    pub row_lanes: u32,
    /// Norms one lane per row (CPU adapters) instead of `row_lanes` per row.
    pub norm_rows: bool,
    /// RMSNorms whose output only one GEMM reads are fused into it
    /// ([`gemm::RowNorm`]) instead of run as a kernel of their own (by
    /// default wherever the GEMM is not the register-blocked one).
    pub fuse_norms: bool,
    /// Lanes of the select kernel's one workgroup.
    pub select_lanes: u32,
    pub mha: mha::MhaTiling,
    pub resize: resize::ResizeVariant,
    /// The families forced over their rule, and by what.
    forced: Vec<(&'static str, &'static str)>,
    /// What the rules looked at.
    software: bool,
    subgroups8: bool,
}

/// One line of [`KernelChoice::report`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FamilyChoice {
    pub family: &'static str,
    pub version: String,
    pub why: String,
}

impl std::fmt::Display for FamilyChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:<18} {:<10} {}", self.family, self.version, self.why)
    }
}

impl KernelChoice {
    /// Every family's rule for the adapter, with `overrides` forced over them.
    pub fn for_gpu(gpu: &Gpu, overrides: &Overrides) -> Result<Self> {
        let o = |f: &str| overrides.get(f);
        // Every `gemm=` entry sets its own lane block, the last one the
        // version: `gemm=rb16,gemm=sg8` runs sg8, and rb16 where rb is forced.
        let (mut gemm, mut gemm_cols, mut gemm_block) =
            (gemm::GemmVariant::for_gpu(gpu), None, None);
        for name in overrides.all("gemm") {
            let (variant, block) = gemm::version(name)?;
            gemm = variant;
            match variant {
                gemm::GemmVariant::Subgroup => gemm_cols = block,
                gemm::GemmVariant::RegisterBlocked => gemm_block = block,
                gemm::GemmVariant::Tiled => {}
            }
        }
        let mut choice = KernelChoice {
            gemm,
            gemm_cols,
            gemm_block,
            gemm_backward_sg: gemm::backward::subgroup_version(gpu, o("gemm_backward"))?,
            attention: attention::AttentionVariant::choose(gpu, o("attention"))?,
            stored_scores: attention::stored_scores(o("attention_stats"))?,
            row_lanes: norm::row_lanes(gpu, o("row_lanes"))?,
            norm_rows: norm::norm_rows(gpu, o("norm"))?,
            fuse_norms: gemm::fuse_norms(o("norm_fusion"), gemm)?,
            select_lanes: select::workgroup_size(gpu, o("select_lanes"))?,
            mha: mha::MhaTiling::choose(gpu, |f| o(f).map(str::to_string))?,
            resize: resize::ResizeVariant::choose(o("resize"))?,
            forced: Vec::new(),
            software: gpu.is_software(),
            subgroups8: gpu.subgroup_size() == Some(8),
        };
        choice.check_gemm()?;
        for (family, _) in FAMILIES {
            if o(family).is_some() {
                choice.forced.push((family, ENV));
            }
        }
        Ok(choice)
    }

    /// Forces `overrides` over this choice, family by family (what
    /// [`crate::Kernels::with_choice`] does): a family not named keeps its
    /// version (the norm placement does not follow a forced GEMM here).
    pub fn apply(&mut self, gpu: &Gpu, overrides: &Overrides, by: &'static str) -> Result<()> {
        for (family, version) in &overrides.entries {
            let v = Some(version.as_str());
            match *family {
                "gemm" => {
                    let (variant, block) = gemm::version(version)?;
                    self.gemm = variant;
                    match variant {
                        gemm::GemmVariant::Subgroup => self.gemm_cols = block,
                        gemm::GemmVariant::RegisterBlocked => self.gemm_block = block,
                        gemm::GemmVariant::Tiled => {}
                    }
                    self.check_gemm()?;
                }
                "gemm_backward" => {
                    self.gemm_backward_sg = gemm::backward::subgroup_version(gpu, v)?
                }
                "norm_fusion" => self.fuse_norms = gemm::fuse_norms(v, self.gemm)?,
                "attention" => self.attention = attention::AttentionVariant::choose(gpu, v)?,
                "attention_stats" => self.stored_scores = attention::stored_scores(v)?,
                "norm" => self.norm_rows = norm::norm_rows(gpu, v)?,
                "row_lanes" => self.row_lanes = norm::row_lanes(gpu, v)?,
                "select_lanes" => self.select_lanes = select::workgroup_size(gpu, v)?,
                "resize" => self.resize = resize::ResizeVariant::choose(v)?,
                mha_family => {
                    let one = mha::MhaTiling::choose(gpu, |f| {
                        (f == mha_family).then(|| version.clone())
                    })?;
                    match mha_family {
                        "mha" => self.mha.lane = one.lane,
                        "mha_rows" => self.mha.rows = one.rows,
                        "mha_keys" => self.mha.keys = one.keys,
                        _ => self.mha.max_lanes = one.max_lanes,
                    }
                }
            }
            self.force(family, by);
        }
        Ok(())
    }

    /// Marks `family` as forced by `by` (for the report).
    pub(crate) fn force(&mut self, family: &'static str, by: &'static str) {
        self.forced.retain(|f| f.0 != family);
        self.forced.push((family, by));
    }

    pub(crate) fn check_gemm(&self) -> Result<()> {
        if self.gemm == gemm::GemmVariant::Subgroup && !self.subgroups8 {
            return Err(Error::Invalid {
                op: "GEMM variant",
                detail: "the subgroup GEMM needs subgroups of exactly 8 lanes".into(),
            });
        }
        Ok(())
    }

    /// Per family, the version chosen and why: the rule's reason, or what
    /// forced it.
    pub fn report(&self) -> Vec<FamilyChoice> {
        let mut all: Vec<FamilyChoice> = FAMILIES
            .iter()
            .map(|&(family, _)| {
                let (version, rule) = self.version_and_rule(family);
                let why = match self.forced.iter().find(|f| f.0 == family) {
                    Some((_, by)) => format!("forced by {by}"),
                    None => rule,
                };
                FamilyChoice {
                    family,
                    version,
                    why,
                }
            })
            .collect();
        all.extend(SINGLE.iter().map(|&(family, version, why)| FamilyChoice {
            family,
            version: version.into(),
            why: why.into(),
        }));
        all
    }

    /// A family's version, and the reason its rule gives for it here.
    fn version_and_rule(&self, family: &str) -> (String, String) {
        let adapter = match (self.software, self.subgroups8) {
            (true, true) => "CPU adapter with 8-lane subgroups",
            (true, false) => "CPU adapter without 8-lane subgroups",
            (false, _) => "hardware adapter",
        };
        let per_part = |forced: Option<u32>, name: &str, rule: &str| match forced {
            Some(b) => (format!("{name}{b}"), String::new()),
            None => (
                name.to_string(),
                format!("; lane block per weight part: {rule}"),
            ),
        };
        match family {
            "gemm" => {
                let (version, blocks) = match self.gemm {
                    gemm::GemmVariant::Subgroup => {
                        per_part(self.gemm_cols, "sg", "sg8 from 512 rows, sg4 below")
                    }
                    gemm::GemmVariant::RegisterBlocked => per_part(
                        self.gemm_block,
                        "rb",
                        "rb16 for f32 from 512 rows, else rb8",
                    ),
                    gemm::GemmVariant::Tiled => ("tiled".into(), String::new()),
                };
                (version, format!("{adapter}{blocks}"))
            }
            "gemm_backward" => (
                if self.gemm_backward_sg {
                    "sg"
                } else {
                    "portable"
                }
                .into(),
                "sg with 8-lane subgroups (dY by broadcast), else portable".into(),
            ),
            "norm_fusion" => (
                if self.fuse_norms { "gemm" } else { "apart" }.into(),
                "fused into the GEMM except under the register-blocked one".into(),
            ),
            "attention" => (self.attention.name().into(), adapter.into()),
            "attention_stats" => (
                if self.stored_scores {
                    "stored"
                } else {
                    "recompute"
                }
                .into(),
                "scores stored for the statistics where version and size allow".into(),
            ),
            "norm" => (
                if self.norm_rows { "rows" } else { "lanes" }.into(),
                "one lane per row on CPU adapters, a workgroup per row on hardware".into(),
            ),
            "row_lanes" => (
                self.row_lanes.to_string(),
                "32 on CPU adapters (fewer reduction steps), 256 on hardware".into(),
            ),
            "select_lanes" => (
                self.select_lanes.to_string(),
                "64 on CPU adapters, 256 on hardware".into(),
            ),
            "mha" => (
                if self.mha.lane { "lane" } else { "tiled" }.into(),
                "one softmax per lane on CPU adapters, workgroup tiles on hardware".into(),
            ),
            "mha_rows" => (
                self.mha.rows.map_or("auto".into(), |r| r.to_string()),
                "32 queries a workgroup where keys are few, else 16".into(),
            ),
            "mha_keys" => (self.mha.keys.to_string(), "the default tile".into()),
            "mha_lanes" => (self.mha.max_lanes.to_string(), "the default cap".into()),
            _ => (
                self.resize.name().into(),
                "separable: faster on every adapter measured".into(),
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_parse_and_name_an_unknown_family() {
        let o = Overrides::parse(" gemm=sg8 , attention=sg-lane,gemm=rb").unwrap();
        assert_eq!(o.get("gemm"), Some("rb"));
        assert_eq!(o.get("attention"), Some("sg-lane"));
        assert_eq!(o.get("mha"), None);
        assert!(Overrides::parse("").unwrap().is_empty());
        let e = Overrides::parse("gemm=sg,gem=sg").unwrap_err().to_string();
        assert!(e.contains("D2VLA_KERNELS") && e.contains("'gem'"), "{e}");
        assert!(e.contains("attention_stats") && e.contains("resize"), "{e}");
        let e = Overrides::parse("gemm").unwrap_err().to_string();
        assert!(e.contains("family=version"), "{e}");
    }
}
