/// One reconstructed tree, in the local frame of its [`crate::TreeInput`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TreeCloud {
    /// The tree id of the input.
    pub id: u64,
    /// Point positions (x east, y north, z up above the ground at the apex), metres.
    pub positions: Vec<[f32; 3]>,
    /// sRGB colours, one per point.
    pub colours: Vec<[u8; 3]>,
    /// Unit normals, one per point, or none where they were not estimated (the network's
    /// engine estimates them only when asked: `InferenceParams::normal_neighbours`).
    pub normals: Vec<[f32; 3]>,
}

impl TreeCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// `true` when the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    fn push(&mut self, p: [f32; 3], c: [u8; 3], n: [f32; 3]) {
        self.positions.push(p);
        self.colours.push(c);
        self.normals.push(n);
    }

    pub(crate) fn push_point(&mut self, p: glam::Vec3, c: [u8; 3], n: glam::Vec3) {
        self.push(p.to_array(), c, n.normalize_or(glam::Vec3::Z).to_array());
    }

    /// A point without a normal (a cloud whose normals are not estimated).
    pub(crate) fn push_unoriented(&mut self, p: [f32; 3], c: [u8; 3]) {
        self.positions.push(p);
        self.colours.push(c);
    }
}
