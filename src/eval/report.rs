//! The evaluation's outputs: the paper-style table and the JSON report.
use serde::Serialize;

/// MMD / COV / 1-NNA for one distance.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct SetScores {
    pub mmd: f64,
    pub cov: f64,
    pub nna: f64,
}

/// Mesh-quality rates over the generated meshes that loaded (fractions).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct MeshRates {
    pub watertight: f64,
    pub manifold: f64,
    pub self_intersecting: f64,
    pub mean_vertices: f64,
    pub mean_faces: f64,
    pub meshes: usize,
}

/// Every number of one evaluation, unscaled; `None` = not computed.
#[derive(Clone, Debug, Default)]
pub struct EvalReport {
    pub cd: Option<SetScores>,
    pub emd: Option<SetScores>,
    pub lfd: Option<SetScores>,
    pub jsd: Option<f64>,
    pub mesh: Option<MeshRates>,
    /// What a perfect generator's 1-NNA is on average at these set sizes
    /// ([`super::metrics::nna_ideal`]).
    pub nna_ideal: Option<f64>,
    /// Point count, normalization, EMD variant, seed, set sizes, failures, timings...
    pub protocol: serde_json::Value,
}

impl EvalReport {
    /// The JSON report: exactly the keys of the issue at the top level, raw values.
    pub fn to_json(&self) -> serde_json::Value {
        let f = |s: &Option<SetScores>, g: fn(&SetScores) -> f64| s.as_ref().map(g);
        let mut protocol = self.protocol.clone();
        if let (Some(v), Some(obj)) = (self.nna_ideal, protocol.as_object_mut()) {
            obj.insert("nna_ideal".into(), v.into());
        }
        if let (Some(m), Some(obj)) = (&self.mesh, protocol.as_object_mut()) {
            obj.insert(
                "mesh_stats".into(),
                serde_json::json!({
                    "meshes": m.meshes, "mean_vertices": m.mean_vertices, "mean_faces": m.mean_faces
                }),
            );
        }
        serde_json::json!({
            "mmd_cd": f(&self.cd, |s| s.mmd),
            "cov_cd": f(&self.cd, |s| s.cov),
            "nna_cd": f(&self.cd, |s| s.nna),
            "mmd_emd": f(&self.emd, |s| s.mmd),
            "cov_emd": f(&self.emd, |s| s.cov),
            "nna_emd": f(&self.emd, |s| s.nna),
            "mmd_lfd": f(&self.lfd, |s| s.mmd),
            "cov_lfd": f(&self.lfd, |s| s.cov),
            "nna_lfd": f(&self.lfd, |s| s.nna),
            "jsd": self.jsd,
            "watertight": self.mesh.map(|m| m.watertight),
            "manifold": self.mesh.map(|m| m.manifold),
            "self_intersecting": self.mesh.map(|m| m.self_intersecting),
            "protocol": protocol,
        })
    }

    /// The table laid out like the paper's: rows MMD / COV / 1-NNA, columns CD (×10³),
    /// EMD (×10), LFD (integer); COV and 1-NNA in %; then JSD (×10²) and the mesh rates.
    pub fn table(&self) -> String {
        let cell = |v: Option<f64>, scale: f64, decimals: usize| match v {
            Some(x) if x.is_finite() => format!("{:.*}", decimals, x * scale),
            Some(_) => "nan".to_string(),
            None => "-".to_string(),
        };
        let mut out = String::new();
        out.push_str(&format!(
            "{:<14}{:>12}{:>12}{:>12}\n",
            "", "CD (x10^3)", "EMD (x10)", "LFD"
        ));
        let rows: [(&str, fn(&SetScores) -> f64, [f64; 3], [usize; 3]); 3] = [
            ("MMD (lower)", |s| s.mmd, [1e3, 10.0, 1.0], [3, 3, 0]),
            ("COV % (higher)", |s| s.cov, [100.0; 3], [2; 3]),
            ("1-NNA % (->50)", |s| s.nna, [100.0; 3], [2; 3]),
        ];
        for (label, get, scales, decimals) in rows {
            out.push_str(&format!(
                "{:<14}{:>12}{:>12}{:>12}\n",
                label,
                cell(self.cd.as_ref().map(get), scales[0], decimals[0]),
                cell(self.emd.as_ref().map(get), scales[1], decimals[1]),
                cell(self.lfd.as_ref().map(get), scales[2], decimals[2]),
            ));
        }
        if let Some(ideal) = self.nna_ideal {
            out.push_str(&format!(
                "  (1-NNA of a perfect generator at these set sizes: {} %)\n",
                cell(Some(ideal), 100.0, 2)
            ));
        }
        out.push_str(&format!(
            "JSD (x10^2, lower)        {}\n",
            cell(self.jsd, 100.0, 3)
        ));
        match &self.mesh {
            Some(m) => {
                out.push_str(&format!(
                    "Watertight % (higher)     {}\n",
                    cell(Some(m.watertight), 100.0, 2)
                ));
                out.push_str(&format!(
                    "Manifold %                {}\n",
                    cell(Some(m.manifold), 100.0, 2)
                ));
                out.push_str(&format!(
                    "Self-intersection % (lower) {}\n",
                    cell(Some(m.self_intersecting), 100.0, 2)
                ));
                out.push_str(&format!(
                    "Mean vertices / faces     {:.0} / {:.0}  (over {} meshes)\n",
                    m.mean_vertices, m.mean_faces, m.meshes
                ));
            }
            None => out.push_str("Watertight / manifold / self-intersection: -\n"),
        }
        out
    }
}
